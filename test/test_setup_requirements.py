"""setup.py declares what the code imports, with lower bounds only (no CUDA-specific torch), and
requirements.txt pins a version of each that satisfies them (the Makefile installs the package with
``--no-deps`` on top of it)."""
from __future__ import annotations

import ast
import importlib.metadata
import os
import runpy
import sys
import xml.etree.ElementTree as ET
from unittest import mock

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from conftest import ROOT


@pytest.fixture(scope="module")
def setup_kwargs() -> dict:
    captured: dict = {}
    cwd = os.getcwd()
    os.chdir(ROOT)  # setup.py globs relative to the source folder, as pip and colcon run it
    try:
        with mock.patch("setuptools.setup", lambda **kwargs: captured.update(kwargs)):
            runpy.run_path(str(ROOT / "setup.py"), run_name="__main__")
    finally:
        os.chdir(cwd)
    return captured


def _requirements(kwargs: dict) -> list[Requirement]:
    extras = [r for reqs in kwargs["extras_require"].values() for r in reqs]
    return [Requirement(r) for r in kwargs["install_requires"] + extras]


def _pins() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "requirements.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, _, version = line.partition("==")
            assert version, f"requirements.txt: {line!r} is not pinned with =="
            pins[canonicalize_name(name)] = version
    return pins


def test_runtime_dependencies_have_lower_bounds_only(setup_kwargs):
    core = {canonicalize_name(Requirement(r).name) for r in setup_kwargs["install_requires"]}
    assert {"numpy", "scipy", "torch", "torchdiffeq", "rosbags", "pyyaml", "tqdm", "kiss-icp", "small-gicp"} <= core
    for req in _requirements(setup_kwargs):
        assert req.specifier and all(spec.operator == ">=" for spec in req.specifier), str(req)
        assert "+" not in str(req.specifier), f"{req}: a local (CUDA/CPU) build tag"
    assert {"sim", "baselines", "plots", "test", "all"} <= set(setup_kwargs["extras_require"])
    assert "genz-icp>=0.3" in setup_kwargs["extras_require"]["all"]


def test_requirements_txt_pins_satisfy_setup_py(setup_kwargs):
    pins = _pins()
    for req in _requirements(setup_kwargs):
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} is required by setup.py but not pinned in requirements.txt"
        assert req.specifier.contains(pins[name], prereleases=True), f"{req} vs requirements.txt {pins[name]}"


def _distributions(module: str) -> list[str]:
    """Installed distributions providing top-level ``module`` (also a bare extension module file)."""
    found = importlib.metadata.packages_distributions().get(module)
    if found:
        return found
    return [d.metadata["Name"] for d in importlib.metadata.distributions()
            if any(f.parts[0].split(".")[0] == module for f in d.files or [])]


def test_every_imported_module_is_declared(setup_kwargs):
    """Third-party imports: a setup.py requirement (core or extra), else a ROS package in package.xml."""
    modules: set[str] = set()
    for path in (ROOT / "pointdifformer_ros").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                modules.update(alias.name.split(".")[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                modules.add(node.module.split(".")[0])
    manifest = ET.parse(ROOT / "package.xml").getroot()
    ros_packages = {e.text.strip() for tag in ("depend", "exec_depend") for e in manifest.findall(tag)}
    third_party = modules - set(sys.stdlib_module_names) - ros_packages - {"pointdifformer_ros"}
    assert {"torch", "numpy", "yaml", "kiss_icp"} <= third_party  # the scan sees the code
    declared = {canonicalize_name(r.name) for r in _requirements(setup_kwargs)}
    undeclared = sorted(m for m in third_party if not {canonicalize_name(d) for d in _distributions(m)} & declared)
    assert undeclared == [], "imported, but in neither setup.py nor package.xml"


def test_data_files_install_config_launch_and_rviz(setup_kwargs):
    data = dict(setup_kwargs["data_files"])
    assert "config/pointdifformer.rviz" in data["share/pointdifformer_ros/config"]
    assert "config/pointdifformer.yaml" in data["share/pointdifformer_ros/config"]
    assert data["share/pointdifformer_ros/launch"] == ["launch/odometry.launch.py"]
    assert data["share/pointdifformer_ros"] == ["package.xml"]
