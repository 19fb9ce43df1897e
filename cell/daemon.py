"""``cell daemon``: the cell as a long-running service, commanded over Zenoh.

Queryables ``kincell/<cell>/cmd/{start,pause,resume,abort,status}`` (``cell ctl`` is the client),
a liveliness token ``kincell/<cell>/alive``, progress on ``campaign/progress``. One campaign runs
at a time, on a worker thread. SIGTERM finishes the reading in hand, lets the recorder close its
segment and exits 0; under systemd it reports READY, STOPPING and pets the watchdog while the
worker is healthy.

Without listen/connect endpoints in the config the daemon listens on a Unix socket only its own
user may reach (``cell.record.bus.default_endpoint``), where ``cell ctl`` of that user finds it;
exposing it beyond the host needs authentication and an ACL (``cell.record.bus``). Its
logging (the campaigns' events included) goes to the cell's ``log`` topic as well as its own
log; a refused command (wrong state, bad plan) is one warning line there, not a traceback.
"""
from __future__ import annotations

import logging
import signal
import threading
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from cell.record import messages as msg
from cell.record.bus import Bus, RequestRefused, daemon_bus_config
from cell.record.logbridge import publish_logs
from cell.config import CellConfig
from cell.runner import RunHooks, RunOptions, RunResult, resume_store, run_campaign, start_campaign
from cell.sequencer import Sequencer
from cell.systemd import Watchdog, notify
from solver.errors import InputError

log = logging.getLogger(__name__)

COMMANDS = msg.COMMANDS
# what a command's refusal looks like: the operator's mistake or the campaign's state, not a fault
REFUSALS = (InputError, ValueError, TypeError, RuntimeError, OSError)


@dataclass
class _Job:
    store: Any
    thread: threading.Thread
    sequencer: Sequencer | None = None
    stop_as: str | None = None              # "paused" or "aborted" when an operator stopped it
    result: RunResult | None = None
    error: str | None = None
    progress: dict | None = field(default=None)


class Daemon:
    def __init__(self, config: CellConfig) -> None:
        self.config = config
        self._lock = threading.Lock()
        self._job: _Job | None = None
        self._last_campaign: Path | None = None
        self._terminate = threading.Event()
        self.bus = Bus(config.cell, daemon_bus_config(config.bus))
        self._logs = ExitStack()
        try:
            self._logs.enter_context(publish_logs(self.bus))
            for name in COMMANDS:
                self.bus.serve(f"{msg.CMD}/{name}", _refusing(getattr(self, f"_cmd_{name}")))
            self._token = self.bus.alive_token(msg.ALIVE)
        except BaseException:
            self._logs.close()
            self.bus.close()
            raise

    # ------------------------------------------------------------------------ commands
    def _cmd_start(self, payload: dict | None) -> dict:
        payload = payload or {}
        if "plan" not in payload:
            raise ValueError("start needs {plan: PATH}")
        with self._lock:
            self._require_idle()
            store = start_campaign(Path(payload["plan"]), Path(payload["campaign"]) if payload.get("campaign") else None,
                                   self.config)
            self._launch(store, self._options(payload), resumed=False)
        return {"campaign": str(store.directory.resolve()), "state": "running"}

    def _cmd_resume(self, payload: dict | None) -> dict:
        payload = payload or {}
        with self._lock:
            self._require_idle()
            directory = Path(payload["campaign"]) if payload.get("campaign") else self._last_campaign
            if directory is None:
                raise ValueError("resume needs {campaign: DIR}: no campaign has run in this daemon")
            store = resume_store(directory)
            self._launch(store, self._options(payload), resumed=True)
        return {"campaign": str(store.directory.resolve()), "state": "running"}

    def _cmd_pause(self, payload: dict | None) -> dict:
        return self._stop_job("paused")

    def _cmd_abort(self, payload: dict | None) -> dict:
        return self._stop_job("aborted")

    def _cmd_status(self, payload: dict | None) -> dict:
        with self._lock:
            job = self._job
            if job is None:
                return {"state": "idle", "campaign": None if self._last_campaign is None else str(self._last_campaign)}
            if job.thread.is_alive():     # pausing / aborting: the reading in hand comes first
                state = {"paused": "pausing", "aborted": "aborting"}.get(job.stop_as or "", "running")
            elif job.error:
                state = "error"
            else:
                state = job.stop_as or (job.result.state if job.result else "error")
            return {"state": state, "campaign": str(job.store.directory.resolve()), "progress": job.progress,
                    "detail": job.error or (job.result.detail if job.result else ""),
                    "calibration": str(job.result.calibration) if job.result and job.result.calibration else None}

    # ------------------------------------------------------------------------ jobs
    def _options(self, payload: dict) -> RunOptions:
        return RunOptions(dwell_s=payload.get("dwell"), time_scale=payload.get("time_scale"),
                          seed=payload.get("seed"), solve=not payload.get("no_solve", False))

    def _require_idle(self) -> None:
        if self._job is not None and self._job.thread.is_alive():
            raise RuntimeError(f"a campaign is running: {self._job.store.directory}")

    def _launch(self, store, options: RunOptions, resumed: bool) -> None:
        job = _Job(store, threading.Thread(target=lambda: self._work(job, options, resumed),
                                           name="campaign", daemon=True))
        self._job, self._last_campaign = job, store.directory.resolve()
        job.thread.start()

    def _work(self, job: _Job, options: RunOptions, resumed: bool) -> None:
        def on_sequencer(sequencer: Sequencer) -> None:
            job.sequencer = sequencer
            if job.stop_as or self._terminate.is_set():
                sequencer.request_stop()
        hooks = RunHooks(on_sequencer=on_sequencer,
                         on_progress=lambda p: setattr(job, "progress", msg.to_dict(p)))
        try:
            job.result = run_campaign(job.store, self.config, options, resumed=resumed, hooks=hooks, bus=self.bus)
            if job.stop_as:
                job.store.write_info(self.config.cell, job.stop_as)
        except Exception as err:    # reported in status; the daemon itself goes on
            log.exception("campaign failed")
            job.error = f"{type(err).__name__}: {err}"

    def _stop_job(self, as_state: str) -> dict:
        with self._lock:
            job = self._job
            if job is None or not job.thread.is_alive():
                raise RuntimeError("no campaign is running")
            job.stop_as = as_state
            if job.sequencer is not None:
                job.sequencer.request_stop()
        return {"campaign": str(job.store.directory.resolve()),
                "state": {"paused": "pausing", "aborted": "aborting"}[as_state]}

    # ------------------------------------------------------------------------ lifetime
    def run_forever(self) -> int:
        """Serve until SIGTERM / SIGINT; then stop the campaign after the reading in hand."""
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: self._terminate.set())
        notify("READY=1")
        with Watchdog(self._healthy):
            self._terminate.wait()
            notify("STOPPING=1")
            self.shutdown()
        return 0

    def _healthy(self) -> bool:
        job = self._job
        return job is None or job.error is None

    def shutdown(self) -> None:
        self._terminate.set()
        with self._lock:
            job = self._job
            if job is not None and job.sequencer is not None:
                job.sequencer.request_stop()
        if job is not None:
            job.thread.join()
        self._logs.close()
        self.bus.close()


def _refusing(command: Callable[[dict | None], dict]) -> Callable[[dict | None], dict]:
    """``command`` with its refusals raised as ``RequestRefused``: the operator gets the reason,
    the log one line. Anything else stays what it is, a fault, and is logged with its trace."""
    def handler(payload: dict | None) -> dict:
        try:
            return command(payload)
        except REFUSALS as err:
            raise RequestRefused(str(err) or type(err).__name__) from None
    return handler
