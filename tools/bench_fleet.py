#!/usr/bin/env python3
"""Fleet benchmark: 1, 4 and 8 simulated cells through one router on this machine, in one run.

Each cell is its own daemon process, a client of ``cell router`` on loopback with the fleet's
ACL, running a campaign of the plan at time scale 0 (so the figures are the cell's and the
bus's own cost, not motion or dwell; each cell then solves and reports, as a daemon does); ``cell archive`` copies every record. Measured per fleet
size: campaign wall time (ratio to one cell) and the part until every configuration was measured, messages per second delivered by the router to
one observer and copied by the archive, how long ``cell fleet status`` takes mid-run, how long the archive trails the last cell, the router's
and archive's CPU (seconds and share of one core) and peak memory, and the record per campaign.
Then the cell's orchestration overhead per configuration, pipelined against one-at-a-time
acknowledgements on the same disk in the same run (``tools/bench_cell.cell_overhead``), with the
fixed Python loop of ``bench_cell.machine_probe_s`` timed before and after, to say how fast the
machine was (its speed drifts by a factor of two within minutes).

    python tools/bench_fleet.py [--cells 1,4,8] [--plan plans/irb2600.yaml] [--dir DIR] [--json]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from cell.config import load_config
from cell.fleet.archive import same_record
from cell.fleet.commands import fleet_status
from cell.fleet.lab import write_lab
from cell.record.bus import Bus, BusError
from cell.record.segment_reader import read_segment

REPO = Path(__file__).resolve().parent.parent
TICKS = os.sysconf("SC_CLK_TCK")
FINAL = {"finished", "error", "paused", "aborted"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of ``pid`` so far (/proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS


def peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


class Counter:
    """Messages and bytes an observer receives on every cell's keys."""

    def __init__(self) -> None:
        self.messages = self.bytes = 0
        self._lock = threading.Lock()

    def __call__(self, key: str, message: dict) -> None:
        with self._lock:
            self.messages += 1
            self.bytes += len(json.dumps(message))


def run_fleet(n: int, plan: str, root: Path) -> dict:
    cells = [f"cell{i}" for i in range(1, n + 1)]
    lab = write_lab(root, cells, REPO / "plans", free_port())
    logs = root / "logs"
    logs.mkdir()
    procs: list[subprocess.Popen] = []

    def start(name: str, *args: object) -> subprocess.Popen:
        out = open(logs / f"{name}.log", "wb")
        p = subprocess.Popen([sys.executable, "-m", "cell.cli", *map(str, args)], cwd=REPO, stdout=out,
                             stderr=out, stdin=subprocess.DEVNULL)
        procs.append(p)
        return p

    try:
        router = start("router", "router", "--config", lab.router)
        time.sleep(1.0)
        for cell, config in lab.cells.items():
            start(f"daemon-{cell}", "daemon", "--config", config)
        archive = start("archive", "archive", "--root", root / "archive", "--config", lab.clients["archive"])
        counter = Counter()
        with Bus("bench", load_config(lab.clients["maint"]).bus) as bus:
            deadline = time.monotonic() + 120
            while bus.alive_cells() != sorted(cells):
                if time.monotonic() > deadline:
                    raise RuntimeError(f"not every cell joined: {bus.alive_cells()}")
                time.sleep(0.2)
            bus.subscribe("**", counter, cell="*")
            time.sleep(0.5)
            cpu0 = {p: cpu_s(p.pid) for p in (router, archive)}
            m0 = counter.messages
            t0 = time.monotonic()
            for cell in cells:
                bus.request("cmd/start", {"plan": plan, "campaign": "c1"}, cell=cell, timeout_s=10.0)
            s0 = time.monotonic()
            listed = len(fleet_status(bus))          # what `cell fleet status` does, mid-run
            status_s = time.monotonic() - s0
            states: dict[str, str] = {}
            measured: dict[str, float] = {}        # when a cell's last configuration was done
            while True:
                for cell in cells:
                    try:
                        status = bus.request("status", cell=cell, timeout_s=5.0)
                    except BusError:
                        states[cell] = "unreachable"
                        continue
                    states[cell] = status["state"]
                    progress = status.get("progress") or {}
                    if cell not in measured and progress.get("total") and progress.get("done") == progress["total"]:
                        measured[cell] = time.monotonic()
                if set(states.values()) <= FINAL:
                    break
                time.sleep(0.1)
            t1 = time.monotonic()
            delivered = counter.messages - m0
            delivered_bytes = counter.bytes
            while any(same_record(lab.campaigns(c) / "c1", root / "archive" / c / "c1") for c in cells):
                if time.monotonic() - t1 > 300:
                    raise RuntimeError("the archive did not catch up within 300 s")
                time.sleep(0.2)
            t2 = time.monotonic()
            cpu1 = {p: cpu_s(p.pid) for p in (router, archive)}
            rss = {p: peak_rss_mb(p.pid) for p in (router, archive)}
        segments = [s for c in cells for s in (lab.campaigns(c) / "c1" / "log").glob("*.mcap")]
        messages = sum(len(read_segment(s).messages) for s in segments)
        seg_bytes = sum(s.stat().st_size for s in segments)
        files_bytes = sum(f.stat().st_size for c in cells for f in (lab.campaigns(c) / "c1").rglob("*") if f.is_file())
        return {"cells": n, "states": sorted(set(states.values())), "wall_s": t1 - t0,
                "measured_s": max(measured.values(), default=t1) - t0,
                "fleet_status_s": status_s, "fleet_status_cells": listed,
                "archive_done_s": t2 - t0, "archive_lag_s": t2 - t1,
                "router_msgs_per_s": delivered / (t1 - t0), "router_kb_per_s": delivered_bytes / 1024 / (t1 - t0),
                "archive_msgs_per_s": messages / (t2 - t0),
                "record_messages_per_campaign": messages / n, "segment_kb_per_campaign": seg_bytes / 1024 / n,
                "campaign_kb": files_bytes / 1024 / n,
                "router_cpu_s": cpu1[router] - cpu0[router], "archive_cpu_s": cpu1[archive] - cpu0[archive],
                "router_cpu_share": (cpu1[router] - cpu0[router]) / (t2 - t0),
                "archive_cpu_share": (cpu1[archive] - cpu0[archive]) / (t2 - t0),
                "router_peak_mb": rss[router], "archive_peak_mb": rss[archive]}
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


def overheads(plan: Path, root: Path, repeat: int) -> tuple[dict, tuple[float, float]]:
    """Orchestration per configuration, pipelined against one-at-a-time acks on the same disk,
    interleaved (``tools/bench_cell.cell_overhead``, the cell benchmark's own measurement), and
    the machine's speed before and after (``bench_cell.machine_probe_s``)."""
    from bench_cell import cell_overhead, machine_probe_s    # tools/ is this script's directory
    out: dict[str, list[float]] = {}
    before = machine_probe_s()
    for i in range(repeat):
        for pipelined in ((True, False) if i % 2 == 0 else (False, True)):
            run = cell_overhead(plan, pipelined, root, solve=False)
            out.setdefault("pipelined" if pipelined else "one-at-a-time", []).extend(run.overhead_s)
    return out, (before, machine_probe_s())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0], allow_abbrev=False)
    ap.add_argument("--cells", default="1,4,8")
    ap.add_argument("--plan", type=Path, default=REPO / "plans" / "irb2600.yaml")
    ap.add_argument("--dir", type=Path, help="where campaigns are written (default: a temporary directory)")
    ap.add_argument("--repeat", type=int, default=3, help="campaigns per overhead mode")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    base = Path(tempfile.mkdtemp(prefix="bench-fleet-", dir=args.dir))
    try:
        fleets = [run_fleet(int(n), args.plan.name, base / f"fleet-{n}") for n in args.cells.split(",")]
        modes, probe = overheads(args.plan, base, args.repeat)
    finally:
        shutil.rmtree(base, ignore_errors=True)
    p50 = {mode: float(np.percentile(v, 50)) * 1e3 for mode, v in modes.items()}
    p90 = {mode: float(np.percentile(v, 90)) * 1e3 for mode, v in modes.items()}
    if args.json:
        print(json.dumps({"fleets": fleets, "overhead_p50_ms": p50, "overhead_p90_ms": p90,
                          "machine_probe_s": list(probe)}, indent=2))
        return
    one = fleets[0]["wall_s"]
    table = Table(title=f"kincell fleet benchmark ({args.plan.name}, time scale 0, one router, loopback)")
    for col in ("cells", "wall s (x 1st)", "measuring s", "fleet status s", "router msg/s (kB/s)", "archive msg/s", "archive lag s",
                "router CPU s (core)", "archive CPU s (core)", "peak MB router / archive", "record / campaign"):
        table.add_column(col)
    for f in fleets:
        table.add_row(str(f["cells"]), f"{f['wall_s']:.2f} ({f['wall_s'] / one:.2f})", f"{f['measured_s']:.2f}",
                      f"{f['fleet_status_s']:.2f} ({f['fleet_status_cells']} listed)",
                      f"{f['router_msgs_per_s']:.0f} ({f['router_kb_per_s']:.0f})", f"{f['archive_msgs_per_s']:.0f}",
                      f"{f['archive_lag_s']:.2f}", f"{f['router_cpu_s']:.2f} ({f['router_cpu_share']:.0%})",
                      f"{f['archive_cpu_s']:.2f} ({f['archive_cpu_share']:.0%})",
                      f"{f['router_peak_mb']:.0f} / {f['archive_peak_mb']:.0f}",
                      f"{f['record_messages_per_campaign']:.0f} msgs, {f['segment_kb_per_campaign']:.0f} kB MCAP "
                      f"({f['campaign_kb']:.0f} kB all)")
    console = Console(width=max(Console().width, 170))
    console.print(table)
    t2 = Table(title="cell orchestration per configuration (same disk, same run; machine probe, a fixed "
                     f"Python loop, {probe[0]:.3f} s before / {probe[1]:.3f} s after)")
    for col in ("acks", "p50 ms", "p90 ms", "note"):
        t2.add_column(col)
    first = next(iter(p50.values()))
    for mode in p50:
        t2.add_row(mode, f"{p50[mode]:.2f}", f"{p90[mode]:.2f}",
                   f"{p50[mode] / first:.2f} of {next(iter(p50))}; target p50 < 3 ms")
    console.print(t2)


if __name__ == "__main__":
    main()
