"""A whole campaign run: bus, recorder, devices, sequencer, then export, solve and report.

``cell run`` and ``cell resume`` call ``run_campaign``; the daemon calls it on a worker thread.
Outcomes: ``finished`` (everything measured and solved), ``stopped`` (SIGTERM / abort after the
reading in hand; resume continues), ``paused`` (a fault a person must clear; resume continues).
"""
from __future__ import annotations

import logging
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from cell.record import messages as msg
from cell.record.bus import Bus
from cell.record.logbridge import publish_logs
from cell.campaign import CampaignRecord, CampaignStore, measured_holdout
from cell.config import CellConfig
from cell.devices import open_devices
from cell.record.segments import SegmentInUseError, recover_segment
from cell.plan import Plan, load_plan
from cell.record.recorder import Recorder
from cell.sequencer import CampaignPaused, CampaignStopped, Sequencer
from solver.errors import InputError

log = logging.getLogger(__name__)


@dataclass
class RunOptions:
    dwell_s: float | None = None
    time_scale: float | None = None
    seed: int | None = None
    solve: bool = True
    method: str = "minimax"


@dataclass
class RunResult:
    state: str                           # finished, stopped, paused
    store: CampaignStore
    detail: str = ""
    calibration: Path | None = None
    report: Path | None = None
    overhead_s: list[float] = field(default_factory=list)
    wall_s: float = 0.0
    simulated_s: float = 0.0


@dataclass
class RunHooks:
    """What a front end (CLI progress bar, daemon) wants to see or control."""

    on_start: Callable[[Sequencer, float], None] | None = None      # (sequencer, estimate_s)
    on_progress: Callable[[msg.ProgressMessage], None] | None = None
    on_sequencer: Callable[[Sequencer], None] | None = None         # to call request_stop()


def start_campaign(plan_path: Path, directory: Path | None, config: CellConfig) -> CampaignStore:
    plan = load_plan(plan_path)
    return CampaignStore.create(plan, directory, config.cell)


def run_campaign(store: CampaignStore, config: CellConfig, options: RunOptions, resumed: bool,
                 hooks: RunHooks | None = None, bus: Bus | None = None) -> RunResult:
    """Run (or resume) the campaign in ``store`` to its end or until it must stop. Without
    ``bus`` it opens the process's own and publishes the cell's logging on it for the run."""
    hooks = hooks or RunHooks()
    plan = store.plan()
    record = store.record(plan)
    store.check_plan(plan, record)             # refuse a changed plan before anything starts
    with ExitStack() as stack:
        if bus is None:                        # our own bus: its log topic carries our logging
            bus = stack.enter_context(Bus(config.cell, config.bus))
            stack.enter_context(publish_logs(bus))
        recorder = None
        if config.recorder.in_process:         # its segment is this campaign's, fixed here
            recorder = Recorder.for_campaign(bus, store, plan)
            stack.callback(recorder.close)
        return _run(store, plan, record, config, options, resumed, hooks, bus, recorder)


def _run(store: CampaignStore, plan: Plan, record: CampaignRecord, config: CellConfig, options: RunOptions,
         resumed: bool, hooks: RunHooks, bus: Bus, recorder: Recorder | None) -> RunResult:
    """The run itself, on the bus (and recorder) ``run_campaign`` set up."""
    started = time.monotonic()
    devices = None
    try:
        devices = open_devices(config, plan, time_scale=options.time_scale, seed=options.seed)
        sequencer = Sequencer(plan, store, devices.robot, devices.tracker, bus, devices.clock,
                              dwell_s=options.dwell_s, on_progress=hooks.on_progress, recorder=recorder)
        if hooks.on_sequencer:
            hooks.on_sequencer(sequencer)
        if hooks.on_start:
            hooks.on_start(sequencer, sequencer.estimated_real_s())
        store.write_info(config.cell, "running")
        try:
            stats = sequencer.run(resumed=resumed, record=record)
        except CampaignStopped:
            sequencer.event(msg.EventKind.STOPPED,
                            "stopped on request after the reading in hand; `cell resume` continues")
            store.write_info(config.cell, "stopped")
            return RunResult("stopped", store, "stopped on request", overhead_s=sequencer.stats.overhead_s,
                             wall_s=time.monotonic() - started, simulated_s=devices.clock.simulated_s)
        except CampaignPaused as paused:
            detail = f"{paused.reason}: {paused.detail}"
            sequencer.event(msg.EventKind.PAUSED, detail, reason=paused.reason)
            store.write_info(config.cell, "paused", reason=detail)
            return RunResult("paused", store, detail, overhead_s=sequencer.stats.overhead_s,
                             wall_s=time.monotonic() - started, simulated_s=devices.clock.simulated_s)
        result = RunResult("finished", store, overhead_s=stats.overhead_s,
                           simulated_s=devices.clock.simulated_s)
        devices.close()
        devices = None
        record = store.record(plan)
        data = store.export_measurements(plan, record)
        if options.solve:
            result.calibration, result.report = _solve_and_report(store, plan, data, record, options)
            sequencer.event(msg.EventKind.SOLVED, f"{options.method}: wrote {result.calibration}")
        sequencer.event(msg.EventKind.FINISHED, f"{len(record.readings)} readings at {len(record.done_poses)} "
                                                f"configurations, {len(record.skipped)} skipped")
        store.write_info(config.cell, "finished")
        result.wall_s = time.monotonic() - started
        return result
    finally:
        if devices is not None:
            devices.close()


def _solve_and_report(store: CampaignStore, plan: Plan, data, record, options: RunOptions) -> tuple[Path, Path]:
    from cell.reporting import write_campaign_report
    from solver.calibrate import calibrate
    from solver.result import write_result
    result = calibrate(plan.robot, data, options.method, holdout=measured_holdout(plan, data))
    path = store.directory / "calibration.yaml"
    write_result(result, path)
    # the same code as `cell report DIR`: exports and report/ from the files just written
    report = write_campaign_report(store.directory).page
    return path, report


def resume_store(directory: Path) -> CampaignStore:
    """The campaign in ``directory``, ready to continue: segments cut by a crash are salvaged
    first (rewritten complete, the original kept as .damaged), so the whole log opens in Foxglove."""
    store = CampaignStore(directory)
    if not store.plan_path.exists():
        raise InputError(directory, "is not a campaign directory (no plan.yaml)")
    record = store.record()
    if record.finished:
        raise InputError(directory, "this campaign has finished; `cell solve` or `cell report` work on it")
    store.check_plan(store.plan(), record)           # refuse before touching anything
    for name in record.incomplete_segments:
        try:
            recover_segment(store.log_dir / name)
        except SegmentInUseError:
            log.info("%s is still being written by a live recorder; left as it is", name)
    return store
