"""package.xml: every key resolves with rosdep on Humble, Jazzy and Kilted, and the ROS packages it
declares are exactly the ones the code imports.

Resolution uses the offline copies in ../shared/rosdep (rosdistro's rosdep databases and each
distribution's package names); those tests skip when it is absent.
"""
from __future__ import annotations

import ast
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import yaml

from conftest import ROOT, SHARED

ROSDEP = SHARED / "rosdep"
# distribution -> the Ubuntu release its binaries are built for (REP 2000)
DISTROS = {"humble": "jammy", "jazzy": "noble", "kilted": "noble"}
DEPEND_TAGS = ("depend", "build_depend", "build_export_depend", "buildtool_depend", "buildtool_export_depend",
               "exec_depend", "test_depend", "doc_depend")
INSTALLERS = ("apt", "pip", "source")


def _manifest() -> ET.Element:
    return ET.parse(ROOT / "package.xml").getroot()


def _dependencies() -> dict[str, set[str]]:
    root = _manifest()
    return {tag: {e.text.strip() for e in root.findall(tag)} for tag in DEPEND_TAGS}


@pytest.fixture(scope="module")
def rosdep_db():
    if not ROSDEP.is_dir():
        pytest.skip("../shared/rosdep not present")
    packages = {d: set((ROSDEP / f"{d}_packages.txt").read_text().split()) for d in DISTROS}
    rules: dict = {}
    for name in ("base.yaml", "python.yaml"):
        rules.update(yaml.safe_load((ROSDEP / name).read_text()))
    return packages, rules


def _ubuntu_rule(rule, codename: str):
    """What a rosdep rule installs on Ubuntu ``codename``: None when it installs nothing there."""
    if not isinstance(rule, dict):
        return None
    os_rule = rule.get("ubuntu", rule.get("*"))
    if isinstance(os_rule, dict) and not set(os_rule) & set(INSTALLERS):  # keyed by release
        os_rule = os_rule.get(codename, os_rule.get("*"))
    return os_rule or None


def test_build_type_is_declared_in_export_only():
    root = _manifest()
    assert root.get("format") == "3"
    assert root.findtext("export/build_type") == "ament_python"
    assert "ament_python" not in {e.text.strip() for e in root.findall("buildtool_depend")}  # not a rosdep key


def test_rule_reader_on_known_shapes():
    assert _ubuntu_rule({"ubuntu": ["python3-numpy"]}, "noble") == ["python3-numpy"]
    assert _ubuntu_rule({"ubuntu": {"*": ["python3-torch"], "focal": None}}, "focal") is None
    assert _ubuntu_rule({"ubuntu": {"*": ["python3-torch"], "focal": None}}, "noble") == ["python3-torch"]
    assert _ubuntu_rule({"ubuntu": {"pip": {"packages": ["rosbags"]}}}, "jammy") == {"pip": {"packages": ["rosbags"]}}
    assert _ubuntu_rule({"debian": ["x"], "fedora": ["x"]}, "jammy") is None
    assert _ubuntu_rule({"ubuntu": {"noble": ["x"]}}, "jammy") is None


@pytest.mark.parametrize("distro", sorted(DISTROS))
def test_every_key_resolves(rosdep_db, distro):
    packages, rules = rosdep_db
    codename = DISTROS[distro]
    keys = set().union(*_dependencies().values())
    assert keys
    unresolved = sorted(k for k in keys if k not in packages[distro] and _ubuntu_rule(rules.get(k), codename) is None)
    assert unresolved == [], f"no rosdep rule for Ubuntu {codename} and no {distro} package: {unresolved}"


def _imported_top_level_modules() -> set[str]:
    names: set[str] = set()
    files = [*(ROOT / "pointdifformer_ros").rglob("*.py"), *(ROOT / "launch").glob("*.py")]
    for path in files:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names.update(alias.name.split(".")[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
    return names


def test_declared_ros_packages_are_the_imported_ones(rosdep_db):
    packages, _ = rosdep_db
    ros_packages = set.intersection(*packages.values())
    deps = _dependencies()
    declared = (deps["depend"] | deps["exec_depend"]) & ros_packages
    imported = (_imported_top_level_modules() & ros_packages) - {"pointdifformer_ros"}
    assert {"rclpy", "rcl_interfaces", "diagnostic_msgs", "launch_ros"} <= imported  # the scan sees the code
    assert sorted(imported - declared) == [], "imported but not declared in package.xml"
    assert sorted(declared - imported) == [], "declared in package.xml but never imported"
