"""Heat kernel signature of a scan (numpy/scipy; runs outside the exported network).

h(x, t) = sum_i exp(-lambda_i t) phi_i(x)^2 over the m smallest eigenpairs of the symmetric
normalised Laplacian of a self-tuning Gaussian kNN graph; see :class:`HKSConfig` for the choices.

Speed: the smallest eigenpairs come from shift-invert Lanczos (ARPACK on (L + 1e-3 I)^-1 via a
sparse LU), which converges in a few restarts because the wanted end of the spectrum becomes the
dominant one; with the Sun et al. time range, m = 16 pairs already match the full-spectrum HKS of a
dense eigendecomposition to ~1e-4 (see ``compare_methods`` and ``pointdifformer bench --hks``).
"""
from __future__ import annotations

import ctypes
import math
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla
from scipy.spatial import cKDTree

from pointdifformer_ros.model.config import HKSConfig, ModelConfig

_SHIFT = 1e-3  # L + shift*I is positive definite even for a disconnected graph (lambda = 0)
_TIME_FACTOR = 4.0 * math.log(10.0)  # exp(-4 ln10) = 1e-4: weight of an eigenpair at the range's ends
_ZERO = 1e-8  # eigenvalues below this are the graph's connected components


class single_threaded_blas:
    """Context: OpenBLAS (numpy's and scipy's) runs on the calling thread only, restored afterwards.

    ARPACK's BLAS calls on 1024-long vectors are far too small for threads; on a busy 2-core machine
    OpenBLAS's spinning worker threads made the shift-invert solve ~15x slower (220 ms vs 15 ms,
    measured). ``openblas_set_num_threads_local`` changes only the calling thread's setting.
    """

    _setters: list | None = None

    @classmethod
    def _find(cls) -> list:
        if cls._setters is None:
            cls._setters = []
            try:
                paths = {line.split()[5] for line in open("/proc/self/maps")
                         if len(line.split()) >= 6 and "openblas" in line.split()[5].lower()}
            except OSError:  # not Linux: leave BLAS threading alone
                paths = set()
            for path in sorted(paths):
                try:
                    fn = ctypes.CDLL(path).openblas_set_num_threads_local
                except (OSError, AttributeError):
                    continue
                fn.argtypes, fn.restype = [ctypes.c_int], ctypes.c_int
                cls._setters.append(fn)
        return cls._setters

    def __enter__(self) -> "single_threaded_blas":
        self._previous = [(fn, fn(1)) for fn in self._find()]
        return self

    def __exit__(self, *exc: object) -> None:
        for fn, previous in self._previous:
            fn(previous)


def knn_laplacian(points: np.ndarray, knn: int) -> sp.csr_matrix:
    """Symmetric normalised Laplacian I - D^-1/2 W D^-1/2 of the self-tuning Gaussian kNN graph."""
    n = points.shape[0]
    k = min(knn, n - 1)
    dist, idx = cKDTree(points.astype(np.float64)).query(points.astype(np.float64), k + 1)
    dist, idx = dist[:, 1:], idx[:, 1:]  # drop self
    scale = np.maximum(dist[:, -1], 1e-9)  # duplicated points can make the k-th distance 0
    weights = np.exp(-dist**2 / (scale[:, None] * scale[idx]))
    rows = np.repeat(np.arange(n), k)
    w = sp.csr_matrix((weights.ravel(), (rows, idx.ravel())), shape=(n, n))
    w = w.maximum(w.T)
    deg = np.asarray(w.sum(axis=1)).ravel()
    inv_sqrt = 1.0 / np.sqrt(np.maximum(deg, 1e-300))
    d = sp.diags(inv_sqrt)
    return (sp.eye(n, format="csr") - d @ w @ d).tocsr()


def smallest_eigenpairs(lap: sp.csr_matrix, m: int, method: str, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """m smallest eigenvalues (ascending) and eigenvectors of a symmetric PSD sparse matrix."""
    n = lap.shape[0]
    # ARPACK needs m < n - 1 and is slower than LAPACK on tiny graphs
    if method == "dense" or n <= max(4 * m, 64):
        lam, phi = np.linalg.eigh(lap.toarray())
        return lam[:m], phi[:, :m]
    v0 = np.random.default_rng(0).standard_normal(n)  # fixed start vector: deterministic output
    try:
        if method == "shift_invert":
            # Our own factorisation of L + shift*I: a symmetric minimum-degree ordering halves the LU's
            # fill-in against scipy's default (COLAMD), ~30 % faster overall (measured at N = 1024).
            lu = sla.splu((lap + _SHIFT * sp.eye(n, format="csr")).tocsc(), permc_spec="MMD_AT_PLUS_A",
                          options={"SymmetricMode": True})
            op_inv = sla.LinearOperator((n, n), matvec=lu.solve, dtype=np.float64)
            lam, phi = sla.eigsh(lap, k=m, sigma=-_SHIFT, which="LM", v0=v0, tol=tol, OPinv=op_inv)
        else:
            lam, phi = sla.eigsh(lap, k=m, which="SM", v0=v0, tol=tol)
    except (sla.ArpackNoConvergence, sla.ArpackError, RuntimeError):  # incl. a singular factorisation
        lam, phi = np.linalg.eigh(lap.toarray())
        return lam[:m], phi[:, :m]
    order = np.argsort(lam)
    return lam[order], phi[:, order]


def hks_times(lam: np.ndarray, num_times: int) -> np.ndarray:
    """Sun et al.'s log-spaced times from the computed spectrum (robust to a disconnected graph)."""
    nonzero = lam[lam > _ZERO]
    lo = nonzero[0] if nonzero.size else 1.0
    hi = max(float(lam[-1]), lo)
    return np.geomspace(_TIME_FACTOR / hi, _TIME_FACTOR / lo, num_times)


def signature(lam: np.ndarray, phi: np.ndarray, num_times: int) -> np.ndarray:
    """Normalised HKS (N, S) from eigenpairs."""
    times = hks_times(lam, num_times)
    lam = np.clip(lam, 0.0, None)  # round-off can give -1e-16
    h = (phi * phi) @ np.exp(-np.outer(lam, times))
    return h / np.maximum(h.mean(axis=0, keepdims=True), 1e-30)


def heat_kernel_signature(points: np.ndarray, config: ModelConfig | HKSConfig) -> np.ndarray:
    """HKS of a scan: points (N, 3) float32 -> (N, S) float32. Deterministic; invariant to rigid motion."""
    cfg = config.hks if isinstance(config, ModelConfig) else config
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] < 3:
        raise ValueError(f"heat_kernel_signature: points must be (N >= 3, 3), got {points.shape}")
    with single_threaded_blas():
        lap = knn_laplacian(points, cfg.knn)
        m = min(cfg.num_eigenpairs, points.shape[0] - 2)
        lam, phi = smallest_eigenpairs(lap, m, cfg.method, cfg.tol)
        return signature(lam, phi, cfg.num_times).astype(np.float32)


def compare_methods(points: np.ndarray, config: HKSConfig, repeats: int = 3) -> dict[str, dict[str, float]]:
    """Time each eigen-solver route and measure its HKS error against the full dense eigendecomposition.

    The reference is the *untruncated* sum over all N eigenpairs at the same times, so the errors
    include truncation. Returns {route: {"ms": best wall time, "max_abs_err": ..., "max_rel_err": ...}}.
    """
    with single_threaded_blas():
        return _compare(points, config, repeats)


def _compare(points: np.ndarray, config: HKSConfig, repeats: int) -> dict[str, dict[str, float]]:
    lap = knn_laplacian(points, config.knn)
    lam_all, phi_all = np.linalg.eigh(lap.toarray())
    m = min(config.num_eigenpairs, points.shape[0] - 2)
    times = hks_times(lam_all[:m], config.num_times)
    ref = (phi_all**2) @ np.exp(-np.outer(np.clip(lam_all, 0, None), times))
    ref /= ref.mean(axis=0, keepdims=True)
    out: dict[str, dict[str, float]] = {}
    routes = [("laplacian", None), ("dense", config.num_eigenpairs), ("eigsh", config.num_eigenpairs),
              ("shift_invert", config.num_eigenpairs), ("shift_invert", 2 * config.num_eigenpairs)]
    for method, pairs in routes:
        best = math.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            if method == "laplacian":
                knn_laplacian(points, config.knn)
            else:
                lam, phi = smallest_eigenpairs(lap, min(pairs, points.shape[0] - 2), method, config.tol)
            best = min(best, time.perf_counter() - t0)
        row = {"ms": best * 1e3}
        if method != "laplacian":
            # evaluate at the reference times so only the eigenpairs differ
            h = (phi**2) @ np.exp(-np.outer(np.clip(lam, 0, None), times))
            h /= h.mean(axis=0, keepdims=True)
            err = np.abs(h - ref)
            row.update(max_abs_err=float(err.max()), max_rel_err=float(err.max() / np.abs(ref).max()))
        out[method if method == "laplacian" or pairs == config.num_eigenpairs else f"{method}_m{pairs}"] = row
    return out
