"""The repository stays small: no large tracked file (wheels, bags, checkpoints) outside the shipped model's folder."""
from __future__ import annotations

import shutil
import subprocess

import pytest

from conftest import ROOT

MAX_BYTES = 1_000_000
ALLOWED = "pointdifformer_ros/models/"  # the shipped model (about 19 MB) and its card


def tracked_files() -> list[str]:
    """Paths ``git ls-files`` lists (skips outside a git checkout)."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    listed = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    return [p for p in listed.decode().split("\0") if p]


def test_no_large_tracked_file_outside_the_model_folder():
    # a file deleted but not yet committed as deleted is still listed: only the ones still here count
    sizes = {p: (ROOT / p).stat().st_size for p in tracked_files() if (ROOT / p).is_file()}
    large = sorted(f"{p} ({n / 1e6:.1f} MB)" for p, n in sizes.items() if n > MAX_BYTES and not p.startswith(ALLOWED))
    assert not large, f"tracked files over {MAX_BYTES / 1e6:.0f} MB outside {ALLOWED}: {', '.join(large)}"


def test_scripts_readme_has_a_row_per_script():
    scripts = sorted(p.name for p in (ROOT / "scripts").iterdir() if p.is_file() and p.name != "README.md")
    rows = [line.split("`")[1] for line in (ROOT / "scripts" / "README.md").read_text().splitlines()
            if line.startswith("| `")]
    assert rows == scripts, "scripts/README.md: one row per script in scripts/, in name order"
