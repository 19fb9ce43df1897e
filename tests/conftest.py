"""Shared test support: the repository's paths, the nominal robot and its simulated world,
``free_port`` and ``wait_for``, and Foxglove's schemas.

Test modules import the plain helpers (``from conftest import free_port, wait_for``); the
fixtures need no import. A module that wants its own simulated world seed sets ``WORLD_SEED``.

Foxglove's published JSON schemas are not part of the project (the cell writes its own copies,
``cell.record.foxglove``); tests that check the cell's 3-D and log messages against Foxglove's
originals find them here, skip where they are absent, and the run's summary says which happened,
so a green run that validated nothing cannot pass for one that did.

Where the schemas are: ``$KINCELL_SHARED`` (the directory of the ``foxglove.*.json`` files, or
one holding it as ``foxglove-schemas/``); without the variable, ``shared/foxglove-schemas`` beside
the checkout, where CI lays it.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import pytest

if TYPE_CHECKING:
    from drivers.sim.world import SimWorld
    from solver.model import RobotModel

REPO = Path(__file__).resolve().parents[1]
ROBOT = REPO / "plans" / "robots" / "irb2600.yaml"       # the nominal IRB 2600 of the shipped plans
RUN_TIMEOUT_S = 300.0                                     # a `cell` process run to its end


def free_port() -> int:
    """A TCP port on loopback that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate: Callable[[], Any], timeout_s: float = 3.0, step_s: float = 0.01) -> bool:
    """Poll ``predicate`` until it is true or ``timeout_s`` passed; its last answer, as a bool."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step_s)
    return bool(predicate())


# ------------------------------------------------------------------------ `cell` processes

class Procs:
    """Child processes of one test, each with stdout/stderr in files; all killed at teardown."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.logs.mkdir(parents=True, exist_ok=True)
        self._children: list[tuple[subprocess.Popen, object, object]] = []
        self._n = 0

    def start(self, name: str, *args: object) -> subprocess.Popen:
        self._n += 1
        stem = self.logs / f"{self._n:02d}-{name}"
        out = open(f"{stem}.out", "wb")
        err = open(f"{stem}.err", "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1", COLUMNS="200")
        proc = subprocess.Popen([sys.executable, "-m", "cell.cli", *map(str, args)], cwd=REPO,
                                stdout=out, stderr=err, stdin=subprocess.DEVNULL, env=env)
        proc.err_path = Path(f"{stem}.err")          # type: ignore[attr-defined]
        self._children.append((proc, out, err))
        return proc

    def run(self, name: str, *args: object, timeout: float = RUN_TIMEOUT_S) -> tuple[int, str]:
        """Run to the end; (exit code, stderr text)."""
        proc = self.start(name, *args)
        rc = proc.wait(timeout=timeout)
        return rc, stderr_of(proc)

    def close(self) -> None:
        for proc, out, err in self._children:
            if proc.poll() is None:
                proc.kill()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                pass
            out.close()
            err.close()


def stderr_of(proc: subprocess.Popen) -> str:
    return proc.err_path.read_text(encoding="utf-8", errors="replace")   # type: ignore[attr-defined]


def kill(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)


@pytest.fixture
def procs(tmp_path: Path):
    p = Procs(tmp_path / "proc-logs")
    try:
        yield p
    finally:
        p.close()


@pytest.fixture(scope="session")
def nominal() -> "RobotModel":
    """The nominal IRB 2600 (``ROBOT``); models are immutable, so one serves every test."""
    from solver.robotfile import load_robot
    return load_robot(ROBOT)


@pytest.fixture(scope="module")
def world(request: pytest.FixtureRequest, nominal: "RobotModel") -> "SimWorld":
    """The simulated world of ``nominal`` drawn with the module's ``WORLD_SEED`` (default 0)."""
    from drivers.sim.world import make_world
    return make_world(nominal, seed=getattr(request.module, "WORLD_SEED", 0))
# the Foxglove message types the cell publishes (cell.record.recorder.FOXGLOVE_TOPICS)
FOXGLOVE_NAMES = ("foxglove.FrameTransforms", "foxglove.SceneUpdate", "foxglove.Log")


def foxglove_schema_dir() -> Path | None:
    """The directory holding Foxglove's schemas of every type the cell publishes, or None."""
    shared = os.environ.get("KINCELL_SHARED")
    if shared:
        candidates = [Path(shared), Path(shared) / "foxglove-schemas"]
    else:
        candidates = [REPO.parent / "shared" / "foxglove-schemas"]
    for directory in candidates:
        if all((directory / f"{name}.json").is_file() for name in FOXGLOVE_NAMES):
            return directory
    return None


@dataclass
class FoxgloveSchemas:
    """Foxglove's schemas for this run, and which of them the tests validated against."""

    directory: Path | None
    requested: bool = False                      # some test asked for them
    used: set[str] = field(default_factory=set)

    def load(self, name: str) -> dict[str, Any]:
        """Foxglove's JSON schema of message type ``name`` (e.g. ``foxglove.SceneUpdate``)."""
        assert self.directory is not None
        schema = json.loads((self.directory / f"{name}.json").read_text(encoding="utf-8"))
        self.used.add(name)
        return schema


_SCHEMAS = pytest.StashKey[FoxgloveSchemas]()


def pytest_configure(config: pytest.Config) -> None:
    config.stash[_SCHEMAS] = FoxgloveSchemas(foxglove_schema_dir())


@pytest.fixture
def foxglove_schemas(request: pytest.FixtureRequest) -> FoxgloveSchemas:
    """Foxglove's published schemas; the test is skipped where they are not found."""
    schemas = request.config.stash[_SCHEMAS]
    schemas.requested = True
    if schemas.directory is None:
        pytest.skip("Foxglove's JSON schemas not found (set KINCELL_SHARED)")
    return schemas


def pytest_terminal_summary(terminalreporter: Any, exitstatus: int, config: pytest.Config) -> None:
    """One line on Foxglove schema validation, when a test of this run needed the schemas."""
    schemas = config.stash.get(_SCHEMAS, None)
    if schemas is None or not schemas.requested:
        return
    if schemas.directory is None:
        line = "Foxglove schema validation: skipped, schemas not found (set KINCELL_SHARED)"
    else:
        line = (f"Foxglove schema validation: validated against {len(schemas.used)} schemas from "
                f"{schemas.directory}")
    terminalreporter.write_line(line)
