"""Training config: the release config is valid and held-out, configs round-trip, bad fields are named."""
from __future__ import annotations

from pathlib import Path

import pytest

from pointdifformer_ros.errors import UserError
from pointdifformer_ros.training.config import config_from_dict, load_config

CONFIGS = Path(__file__).resolve().parents[1] / "config"
RELEASE = CONFIGS / "train_release.yaml"


@pytest.fixture
def trajectory_data(trajectories_root, monkeypatch):
    """The simulator reads the real trajectories from ../shared (the fixture skips without it)."""
    from pointdifformer_ros.simulator.trajectory import DATA_ENV

    monkeypatch.setenv(DATA_ENV, str(trajectories_root.parent))


def _assert_held_out(cfg) -> None:
    """Every segment fits its trajectory; no trajectory or seed is both trained and validated on."""
    from pointdifformer_ros.simulator.trajectory import file_trajectory, parse_trajectory_spec

    for s in cfg.data.train + cfg.data.val:
        if s.kind == "sim" and s.sim["trajectory"] != "random":
            kind, name, start = parse_trajectory_spec(s.sim["trajectory"])
            file_trajectory(kind, name, start, s.sim["frames"])  # raises when a segment runs past the end
    trajectories = lambda specs: {s.sim["trajectory"].rsplit(":", 1)[0] for s in specs  # noqa: E731
                                  if s.kind == "sim" and s.sim["trajectory"] != "random"}
    assert not trajectories(cfg.data.train) & trajectories(cfg.data.val)
    seeds = [s.sim["seed"] for s in cfg.data.train + cfg.data.val if s.kind == "sim"]
    assert len(seeds) == len(set(seeds))


def test_release_config_is_valid_and_its_validation_is_held_out(trajectory_data):
    cfg = load_config(RELEASE)
    assert len(cfg.data.train) >= 50 and {s.sim["preset"] for s in cfg.data.train} == {"urban", "highway", "corridor"}
    assert all(s.sim["sensor"] == "hdl64" for s in cfg.data.train)
    assert cfg.augment.noise.prob > 0 and cfg.augment.noise.sigma[1] >= 0.25
    _assert_held_out(cfg)


def test_global_configs_are_held_out_and_share_one_validation(trajectory_data):
    """The HDL-64E-weighted variant validates on train_global.yaml's pairs, so their shares compare."""
    base = load_config(CONFIGS / "train_global.yaml")
    weighted = load_config(CONFIGS / "train_global_hdl64.yaml")
    for cfg in (base, weighted):
        _assert_held_out(cfg)
    assert weighted.data.val == base.data.val and weighted.data.val_gaps == base.data.val_gaps
    assert weighted.data.val_motion == base.data.val_motion and weighted.preprocess == base.preprocess
    count = lambda cfg, sensor: sum(s.sim["sensor"] == sensor for s in cfg.data.train)  # noqa: E731
    assert count(weighted, "hdl64") == 2 * count(base, "hdl64") and len(weighted.data.train) == 40
    assert {s.name for s in base.data.train} < {s.name for s in weighted.data.train}


def test_config_round_trips_and_expands_segments(tmp_path):
    raw = {"data": {"train": [{"sim": {"preset": "urban", "trajectory": "kitti:00", "frames": 10, "seed": 7,
                                       "starts": [0, 100, 200]}},
                              {"path": "rel/dir", "sequence": "00", "limit": 5}]},
           "train": {"schedule": {"name": "cosine", "warmup_steps": 3}}}
    cfg = config_from_dict(raw, base=tmp_path)
    sims = cfg.data.train[:3]
    assert [s.sim["trajectory"] for s in sims] == ["kitti:00:0", "kitti:00:100", "kitti:00:200"]
    assert [s.sim["seed"] for s in sims] == [7, 8, 9]
    assert cfg.data.train[3].path == str((tmp_path / "rel" / "dir").resolve())
    assert config_from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize("raw, needle", [
    ({"data": {"train": [{"path": "x"}], "variants": 0}}, "data.variants"),
    ({"data": {"train": [{"path": "x"}], "gaps": [0]}}, "data.gaps"),
    ({"data": {"train": [{"path": "x"}]}, "augment": {"dropout": {"prob": 1, "rate": [0.5, 0.2]}}},
     "augment.dropout.rate"),
    ({"data": {"train": [{"path": "x"}]}, "augment": {"nosie": {}}}, "unknown key 'nosie'"),
    ({"data": {"train": [{"path": "x"}]}, "train": {"lr": "fast"}}, "train.lr: expected a number"),
    ({"data": {"train": [{"sim": {"frames": 5, "preset": "moon"}}]}}, "data.train[0].sim: unknown preset"),
    ({"data": {"train": [{"sim": {"frames": 5, "trajectory": "kitti:00:3", "starts": [1]}}]}}, "sim.starts"),
    ({"data": {"train": [{"path": "x", "limit": 1}]}}, "data.train[0].limit"),
    ({"seed": -1, "data": {"train": [{"path": "x"}]}}, "seed"),
    ({"train": {}}, "missing section 'data'"),
])
def test_bad_fields_are_named(raw, needle):
    with pytest.raises(UserError) as info:
        config_from_dict(raw, source="cfg.yaml")
    assert needle in str(info.value) and "\n" not in str(info.value)


def test_validation_motions_stay_put_when_a_run_changes_the_training_motions(tmp_path):
    """train_global.yaml pins data.val_motion: --set data.motion=... changes training, not the held-out pairs."""
    path = Path(__file__).resolve().parents[1] / "config" / "train_global.yaml"
    base = load_config(path)
    small = load_config(path, ["data.motion={ratio: 2.0, max_translation: 4.0, yaw_deg: 20.0}"])
    assert small.data.motion.max_translation == 4.0 and small.data.val_motion == base.data.val_motion
    assert base.data.val_motion.max_translation == 10.0 and base.data.val_motion.yaw_deg == 45.0
    with pytest.raises(UserError, match="data.val_motion"):
        load_config(path, ["data.val_motion={yaw_deg: -1.0}"])
