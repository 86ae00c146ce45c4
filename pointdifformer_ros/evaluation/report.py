"""Replay's plain-text reports: the results table, the robustness table, the pipeline's statistics,
the skipped scans."""
from __future__ import annotations

import textwrap

from pointdifformer_ros.evaluation.robustness import Perturbation
from pointdifformer_ros.evaluation.runner import MODEL_METHOD, MODEL_ONLY_METHOD, MethodRun


def _fmt(value: object, digits: int = 2, scale: float = 1.0) -> str:
    if value is None:
        return "-"
    return f"{float(value) * scale:.{digits}f}"  # type: ignore[arg-type]


def format_table(results: dict[str, dict[str, object]], title: str = "") -> str:
    """Plain-text table: one row per method, with its runtime relative to the first method."""
    cols = [("method", None, 0, 1), ("frames", "frames", 0, 1), ("t MAE", "rte_mae_cm", 2, 1),
            ("t RMSE", "rte_rmse_cm", 2, 1), ("r MAE", "rre_mae_deg", 3, 1), ("r RMSE", "rre_rmse_deg", 3, 1),
            ("RTE", "rte_norm_mae_cm", 2, 1), ("RRE", "rre_geodesic_mae_deg", 3, 1),
            ("RR 5/2", "rr_5deg_2m", 1, 100), ("RR 1/.3", "rr_1deg_0p3m", 1, 100),
            ("t_rel", "kitti_t_rel_pct", 2, 1), ("r_rel", "kitti_r_rel_deg_per_100m", 3, 1),
            ("ATE", "ate_rmse_m", 3, 1), ("ms", "ms_per_scan_mean", 1, 1), ("p95", "ms_per_scan_p95", 1, 1),
            ("Hz", "hz", 1, 1), ("MB", "peak_mem_mb", 0, 1), ("x time", None, 2, 1)]
    ref = next(iter(results.values()), {}).get("ms_per_scan_mean")
    rows = []
    for name, m in results.items():
        row = []
        for label, key, digits, scale in cols:
            if label == "method":
                row.append(name)
            elif label == "x time":
                ms = m.get("ms_per_scan_mean")
                row.append(_fmt(ms / ref if ms and ref else None, digits))  # type: ignore[operator]
            else:
                row.append(_fmt(m.get(key), digits, scale) if key != "frames" else str(m.get(key)))
        rows.append(row)
    header = [c[0] for c in cols]
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    line = lambda cells: "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))
    name0 = next(iter(results), "")
    legend = ("t/r: relative translation (cm) / rotation (deg) error per pair, per component as in the paper "
              "(rte_*, rre_*); RTE/RRE: its norms, MAE (rte_norm_*: cm, rre_geodesic_*: deg); RR: registration recall (%) at 5 deg & 2 m and 1 deg & 0.3 m; "
              "t_rel (%) / r_rel (deg/100 m): KITTI devkit, 100-800 m segments; ATE (m) after SE(3) alignment; "
              f"ms/p95/Hz: steady-state runtime per scan; MB: peak RSS; x time: runtime relative to {name0}")
    parts = ([title] if title else []) + [line(header), line(["-" * w for w in widths])] + [line(r) for r in rows]
    return "\n".join(parts + textwrap.wrap(legend, width=110))


def format_robustness_table(levels: list[dict[str, object]]) -> str:
    """The paper's noise table: per sigma and method, translation / rotation MAE and RMSE and RR."""
    header = ["perturbation", "method", "t MAE cm", "t RMSE cm", "r MAE deg", "r RMSE deg", "RR 5/2 %",
              "fail 2m/5", "fail .3m/1"]
    rows = []
    for level in levels:
        label = ", ".join(f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}" for k, v in level.items() if k != "methods")
        for name, m in level["methods"].items():  # type: ignore[union-attr]
            rows.append([label, name, _fmt(m["rte_mae_cm"]), _fmt(m["rte_rmse_cm"]),
                         _fmt(m["rre_mae_deg"], 3), _fmt(m["rre_rmse_deg"], 3), _fmt(m["rr_5deg_2m"], 1, 100),
                         str(m["failures_5deg_2m"]), str(m["failures_1deg_0p3m"])])
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    fmt = lambda cells: "  ".join(c.rjust(w) for c, w in zip(cells, widths))
    return "\n".join([fmt(header), fmt(["-" * w for w in widths])] + [fmt(r) for r in rows])


def format_pipeline_stats(stats: dict[str, object]) -> str:
    """One line: which initial guess won how often, map restarts, recoveries, degenerate scans, the
    covariance's consistency."""
    cands = ", ".join(f"{k} {v}" for k, v in stats["candidates"].items() if k != "first")  # type: ignore[union-attr]
    rec = int(stats["recoveries"])  # type: ignore[arg-type]
    rec_ms = float(stats["recovery_ms"]) / rec if rec else 0.0  # type: ignore[arg-type]
    return (f"{MODEL_METHOD}: winning initial guess: {cands or '-'}; map restarts {stats['map_restarts']}; "
            f"recoveries {rec} ({rec_ms:.0f} ms each, mirrors refused {stats.get('mirrors', 0)}, cut by the time "
            f"limit {stats.get('recoveries_cut', 0)}); "
            f"degenerate scans {stats['degenerate']}{_consistency(stats.get('covariance'))}")


def format_skips(runs: dict[str, MethodRun], total: int, shown: int = 3) -> list[str]:
    """One warning line per method that skipped scans: how many of ``total``, and the first reasons
    (the model's own row skips what the pipeline skipped, so it has none of its own)."""
    lines = []
    for name, run in runs.items():
        if name == MODEL_ONLY_METHOD or not run.skipped:
            continue
        reasons = "; ".join(f"frame {i}: {why}" for i, why in run.skipped[:shown])
        more = len(run.skipped) - shown
        lines.append(f"warning: {name} skipped {len(run.skipped)} of {total} scans: {reasons}"
                     + (f"; and {more} more" if more > 0 else ""))
    return lines


def _consistency(c: object) -> str:
    if not isinstance(c, dict) or c.get("nees_mean") is None:
        return ""
    return (f"; covariance NEES mean {c['nees_mean']:.2f} (6 if calibrated; translation {c['nees_translation_mean']:.2f}, "
            f"rotation {c['nees_rotation_mean']:.2f}, 3 each), {100 * c['nees_within_95']:.0f} % of pairs within "
            f"the 95 % bound")


def title_of(info: dict[str, object], perturbation: Perturbation) -> str:
    first = int(info["start"])  # type: ignore[arg-type]
    span = f"frames {first}-{first + int(info['frames']) - 1}"  # type: ignore[arg-type]
    extra = ", ".join(f"{k}={v}" for k, v in perturbation.describe().items() if v)
    return f"{info['name']} ({info['kind']}, {span}{', ' + extra if extra else ''})"
