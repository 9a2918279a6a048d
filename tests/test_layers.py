"""The one-way layers of pyproject.toml's import-linter contracts hold, and a wrong import breaks them."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def _lint(tree: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(LINT_IMPORTS), "--no-cache"], cwd=tree, capture_output=True, text=True, timeout=120,
                          env={"PYTHONPATH": str(tree), "PATH": ""})  # fmt: skip


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    """A copy of the packages and the contracts, to break one import in."""
    for pkg in ("slot_companion", "sitl"):
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    return tmp_path


def _append_import(path: Path, line: str) -> None:
    path.write_text(path.read_text() + f"\n{line}\n")


def test_contracts_are_kept():
    proc = _lint(ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "3 kept, 0 broken" in proc.stdout


@pytest.mark.parametrize(
    ("module", "line", "named"),
    [
        # planning may not reach up into evaluation (the old planner bench() did)
        ("slot_companion/planning/ot_mpc.py", "from ..evaluation import chase  # noqa",
         "slot_companion.planning.ot_mpc"),
        # the runtime that flies the drone may not depend on the simulator
        ("slot_companion/runtime/daemon.py", "import sitl.world  # noqa",
         "slot_companion.runtime.daemon -> sitl.world"),
        # the simulator never imports the companion
        ("sitl/world.py", "import slot_companion.geometry  # noqa", "sitl.world -> slot_companion.geometry"),
        # estimation sits below perception
        ("slot_companion/estimation/measurement.py", "from ..perception import features  # noqa",
         "slot_companion.estimation.measurement -> slot_companion.perception.features"),
        # a cycle between two planning modules
        ("slot_companion/planning/result.py", "from . import ot_mpc  # noqa",
         "cycles are allowed in slot_companion.planning"),
    ],
)
def test_a_wrong_import_breaks_a_contract_and_is_named(tree, module, line, named):
    _append_import(tree / module, line)
    proc = _lint(tree)
    assert proc.returncode != 0
    assert "BROKEN" in proc.stdout and named in proc.stdout, proc.stdout
