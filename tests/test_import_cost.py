"""A command imports what it uses (docs/solver.md, "What a command imports").

Structural, not timed: ``cell solve --method sum`` runs in a fresh interpreter and the modules
loaded when it exits are checked. Each name below costs tens to hundreds of milliseconds to
import and serves other commands only (the report, the plots, the minimax QP, the residual's
libraries, the bus, the records); tools/bench_solver.py measures the wall time this buys.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from cell.cli import main

REPO = Path(__file__).resolve().parents[1]
ROBOT = REPO / "plans" / "robots" / "irb2600.yaml"

# Packages `cell solve --method sum` has no use for; and the bus's messages (`cell ctl`'s, the
# daemon's), which the parser of every command once loaded. scipy among them: the sum fit of a
# physical model is numpy's alone, and scipy's import cost the command more than all else it does.
NOT_FOR_SUM = ("scipy", "sklearn", "matplotlib", "jinja2", "osqp", "pinocchio", "zenoh", "mcap", "websockets",
               "cell.record")

# Runs the command as `cell` does, then reports which of NOT_FOR_SUM were loaded, and which
# entry-point groups were looked up (pydantic's plugin search reads every installed
# distribution's at the first schema, ~10 ms).
WRAPPER = r"""
import json, sys
import importlib.metadata
groups = []
def entry_points(**params):
    groups.append(params.get("group"))
    return looked_up(**params)
looked_up, importlib.metadata.entry_points = importlib.metadata.entry_points, entry_points
from cell.cli import main
code = main(sys.argv[2:])
names = json.loads(sys.argv[1])
print(json.dumps({"exit": code, "loaded": sorted(n for n in names if n in sys.modules), "entry_points": groups}))
"""


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("import-cost") / "sim"
    assert main(["simulate", str(ROBOT), "--out", str(out), "--poses", "40", "--seed", "3"]) == 0
    return out


def test_solve_sum_loads_none_of_the_heavy_stacks(data_dir: Path, tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-c", WRAPPER, json.dumps(NOT_FOR_SUM), "solve", "--method", "sum",
                           str(data_dir), "--out", str(tmp_path / "calibration.yaml")],
                          cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["exit"] == 0, done.stderr
    assert report["loaded"] == [], f"`cell solve --method sum` imported {report['loaded']}"
    assert report["entry_points"] == [], f"`cell solve --method sum` searched entry points {report['entry_points']}"
    assert (tmp_path / "calibration.yaml").exists()


# Runs the `cell` program's entry as the console script does, and says at exit how the cyclic
# collector was set (atexit handlers run after sys.exit, before the interpreter's last collections).
PROGRAM = r"""
import atexit, gc, sys
atexit.register(lambda: print("gc", gc.get_threshold()[0], gc.get_freeze_count() > 0, flush=True))
sys.argv = ["cell", *sys.argv[1:]]
from cell.cli import run
run()
"""


def test_the_program_sets_the_collector_and_passes_the_exit_code_on(tmp_path: Path) -> None:
    """``cell`` (``cell.cli.run``) collects the youngest generation every GC_YOUNGEST allocations
    and freezes what it made on the way out; the command's exit code is the process's, for a
    good command and for bad input."""
    from cell.cli import GC_YOUNGEST
    good = subprocess.run([sys.executable, "-c", PROGRAM, "simulate", str(ROBOT), "--out", str(tmp_path / "sim"),
                           "--poses", "5", "--seed", "1"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert good.returncode == 0, good.stderr
    assert good.stdout.strip().splitlines()[-1] == f"gc {GC_YOUNGEST} True"
    bad = subprocess.run([sys.executable, "-c", PROGRAM, "solve", str(tmp_path / "nothing-here")],
                         cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2, bad.stderr
    assert bad.stdout.strip().splitlines()[-1] == f"gc {GC_YOUNGEST} True"


def test_main_in_a_program_of_its_own_leaves_the_collector_alone(tmp_path: Path) -> None:
    """A program (or a test) that calls ``main`` keeps its own collector settings."""
    import gc
    before, frozen = gc.get_threshold(), gc.get_freeze_count()
    assert main(["simulate", str(ROBOT), "--out", str(tmp_path / "sim"), "--poses", "5", "--seed", "1"]) == 0
    assert gc.get_threshold() == before and gc.get_freeze_count() == frozen
