"""ament_python package: installs with colcon in a ROS 2 workspace or with pip in a plain venv."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "pointdifformer_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={PACKAGE: ["models/*.pt2", "models/*.md"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="pointdifformer_ros maintainers",
    maintainer_email="maintainers@pointdifformer-ros.invalid",
    description="PointDifformer LiDAR odometry for ROS 2",
    license="Apache-2.0",
    tests_require=["pytest"],
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            "pointdifformer = pointdifformer_ros.cli:main",
            "odometry_node = pointdifformer_ros.ros.node:main",
        ],
    },
)
