"""LiDAR simulator: procedural scenes, spinning-LiDAR models, Embree ray casting, exact ground truth.

``simulate_sequence(SimConfig(...))`` yields :class:`~pointdifformer_ros.datasets.base.Frame` s;
``write_simulation(out, config, "kitti" | "bag")`` writes them for the dataset readers;
``pointdifformer simulate`` is the command line.
"""
from pointdifformer_ros.simulator.presets import PRESETS
from pointdifformer_ros.simulator.sensors import SENSORS
from pointdifformer_ros.simulator.simulate import SimConfig, SimScan, Simulator, simulate_sequence, write_simulation

__all__ = ["PRESETS", "SENSORS", "SimConfig", "SimScan", "Simulator", "simulate_sequence", "write_simulation"]
