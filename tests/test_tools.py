"""Every tool under tools/ runs: ``--help`` for each, and a tiny real run of each that has a
quick mode (its smallest inputs), so a tool that no longer fits the code it measures (as
``bench_recorder`` once did: ``CampaignStore.create()`` missing arguments) fails here, not when
someone needs its figures. The heavy ones (whole campaigns, daemons, a router) are ``slow``.

Also: what ``cell`` writes in the checkout by default is ignored by git.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from support import QUICK, REPO
TOOLS = sorted((REPO / "tools").glob("*.py"))

# tool -> the arguments of its quickest real run (tools without a quick mode: --help only)
QUICK_RUNS: dict[str, list[str]] = {
    "bench_recorder.py": ["--n", "12"],
    "accuracy_solver.py": ["--seeds", "1", "--poses", "30", "--held-out", "20", "--cases", "geometric"],
    "cli_usage.py": ["--check"],
    "bench_report.py": ["--poses", "30", "--repeat", "1"],
    "bench_auto.py": ["--poses", "60", "--exact", "--workers"],
    "bench_solver.py": ["--quick", "--repeat", "2"],
}
SLOW_RUNS: dict[str, list[str]] = {
    "bench_cell.py": ["--plan", str(QUICK), "--repeat", "1"],
    "bench_fleet.py": ["--cells", "1", "--plan", str(QUICK), "--repeat", "1"],
    "bench_live.py": ["--plan", str(QUICK), "--repeat", "1"],
}
# tools whose smoke run lives beside their own tests (the module named)
OWN_SMOKE_TEST = {"bench_attacks.py": "test_bench_attacks.py", "bench_residual.py": "test_tools_residual.py",
                  "bench_planner.py": "test_tools_planner.py", "bench_attacks_archive.py": "test_archive.py",
                  "study_nested_cv.py": "test_selection_nested.py", "study_coupled.py": "test_selection_coupled.py"}
NO_QUICK_MODE = {"accuracy_real.py": "needs the public UR5 data set's directory"}


def tool(name: str, *args: str, timeout: float) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, COLUMNS="200")
    return subprocess.run([sys.executable, str(REPO / "tools" / name), *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_every_tool_is_accounted_for() -> None:
    names = {p.name for p in TOOLS}
    known = set(QUICK_RUNS) | set(SLOW_RUNS) | set(NO_QUICK_MODE) | set(OWN_SMOKE_TEST)
    assert names == known, f"a tool without a smoke run or a reason: {sorted(names - known)}"
    for name, module in OWN_SMOKE_TEST.items():
        assert name.removesuffix(".py") in (REPO / "tests" / module).read_text(), (name, module)


@pytest.mark.parametrize("path", TOOLS, ids=lambda p: p.name)
def test_help(path: Path) -> None:
    proc = tool(path.name, "--help", timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "usage:" in proc.stdout and "Traceback" not in proc.stderr


@pytest.mark.parametrize("name", sorted(QUICK_RUNS))
def test_quick_run(name: str) -> None:
    proc = tool(name, *QUICK_RUNS[name], timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    assert "Traceback" not in proc.stderr, proc.stderr


def test_bench_solver_runs_the_scipy_row_alone() -> None:
    proc = tool("bench_solver.py", "--scipy-only", "--quick", "--repeat", "2", timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    assert "scipy LM (lmdif)" in proc.stdout and "process wall time" not in proc.stdout, proc.stdout


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SLOW_RUNS))
def test_quick_run_slow(name: str) -> None:
    if name == "bench_live.py" and (shutil.which("node") is None
                                    or not (REPO / "tests" / "live_client" / "node_modules").is_dir()):
        pytest.skip("bench_live drives Foxglove's TypeScript client: needs node and `npm ci` in tests/live_client")
    proc = tool(name, *SLOW_RUNS[name], timeout=900)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]


def test_abbreviated_tool_options_are_refused() -> None:
    proc = tool("accuracy_solver.py", "--seed", "1", timeout=60)      # --seeds, abbreviated
    assert proc.returncode == 2 and "--seed" in proc.stderr, proc.stderr


@pytest.mark.skipif(shutil.which("git") is None or not (REPO / ".git").exists(), reason="not a git checkout")
def test_default_campaign_outputs_are_ignored_by_git() -> None:
    """`cell run plans/irb2600.yaml --campaign demo` (the README's), `cell run` without
    --campaign (campaigns/) and `cell fleet recalibrate` (fleet-recalibration/) write here."""
    for path in ("demo/log/0001.mcap", "campaigns/irb2600-20261224-000000/plan.yaml",
                 "fleet-recalibration/cell1/recalibration.yaml"):
        proc = subprocess.run(["git", "check-ignore", "-q", "--no-index", path], cwd=REPO)
        assert proc.returncode == 0, f"{path} is not ignored by .gitignore"
