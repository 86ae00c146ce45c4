"""docs/parameters.md is the table generated from ros/parameters.py, current with its declarations."""
from __future__ import annotations

from conftest import ROOT
from pointdifformer_ros.ros import parameter_docs
from pointdifformer_ros.ros.parameters import PARAMETERS


def test_parameters_md_is_current():
    assert (ROOT / "docs" / "parameters.md").read_text() == parameter_docs.markdown(), (
        f"docs/parameters.md is stale: run `{parameter_docs.COMMAND}`")


def test_every_parameter_has_a_row_with_type_default_range_and_meaning():
    rows = [line for line in parameter_docs.markdown().splitlines() if line.startswith("| `")]
    assert [r.split("`")[1] for r in rows] == [p.name for p in PARAMETERS]
    assert all(len(r.split(" | ")) == 5 and all(c.strip() for c in r.split(" | ")) for r in rows)


def test_the_command_writes_the_file(tmp_path):
    assert parameter_docs.main([str(tmp_path / "parameters.md")]) == 0
    assert (tmp_path / "parameters.md").read_text() == parameter_docs.markdown()
