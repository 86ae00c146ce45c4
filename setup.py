"""ament_python package: installs with colcon in a ROS 2 workspace or with pip in a plain venv."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "pointdifformer_ros"

# Lower bounds only: torch is whichever build the user has (the CPU wheel, or a CUDA one); the
# tested set is pinned in requirements.txt. torch >= 2.9 reads the model file (torch.export's PT2
# archive with per-program weight configs). rclpy and the message packages come from ROS 2 (or,
# in the plain venv, from requirements.txt).
INSTALL_REQUIRES = [
    "numpy>=1.24",
    "scipy>=1.10",
    "torch>=2.9",
    "torchdiffeq>=0.2.3",
    "rosbags>=0.10",
    "apsw>=3.40",  # rosbags' own SQLite binding; the reader of damaged sqlite3 bags uses it directly
    "PyYAML>=6.0",
    "tqdm>=4.64",
    "kiss-icp>=1.0",  # the default map refinement (refinement: map)
    "small-gicp>=1.0",
]
EXTRAS_REQUIRE = {
    "sim": ["trimesh>=4.0", "embreex>=4.4"],  # pointdifformer simulate (and the embedded demo)
    "baselines": ["genz-icp>=0.3"],  # replay --baseline genz-icp (kiss-icp and icp need only the core)
    "plots": ["matplotlib>=3.5"],  # replay's PNG plots
    "test": ["pytest>=8", "evo>=1.28", "gtsam>=4.3"],  # gtsam: reads replay's pose graph back
}
EXTRAS_REQUIRE["all"] = sorted({r for name in ("sim", "baselines", "plots") for r in EXTRAS_REQUIRE[name]})

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={PACKAGE: ["models/*.pt2", "models/*.md", "ros/*.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml") + glob("config/*.rviz"))),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
    ],
    install_requires=INSTALL_REQUIRES,
    extras_require=EXTRAS_REQUIRE,
    zip_safe=False,
    maintainer="pointdifformer_ros maintainers",
    maintainer_email="maintainers@pointdifformer-ros.invalid",
    description="PointDifformer LiDAR odometry for ROS 2",
    license="Apache-2.0",
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            "pointdifformer = pointdifformer_ros.cli:main",
            "odometry_node = pointdifformer_ros.ros.node:main",
        ],
    },
)
