#!/usr/bin/env python3
"""Recorder benchmark: measurements per second through Zenoh into MCAP under the durable-ack
policy (publish, recorder writes + fsyncs, acknowledges; the next one goes only after the ack),
against baselines run in the same process: the same durable writes straight into a SegmentWriter
(no bus), and non-durable writes (no fsync).

    python tools/bench_recorder.py [--n 2000]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from cell.record import messages as msg
from cell.record.bus import Bus, BusConfig
from cell.record.segments import SegmentWriter
from cell.record.recorder import Recorder
from cell.sequencer import AckWaiter


def measurement(i: int) -> msg.MeasurementMessage:
    return msg.MeasurementMessage(campaign="bench", pose=i // 3 + 1, smr=i % 3 + 1, attempt=0,
                                  joints_deg=[10.0, -20.0, 30.0, 40.0, -50.0, 60.0],
                                  xyz_mm=[1500.0 + i, -300.0, 800.0], sigma_mm=0.017,
                                  predicted_mm=[1500.1 + i, -300.1, 800.1], prediction_error_mm=0.17,
                                  search_radius_mm=10.0, duration_s=1.0, timestamp_ns=time.time_ns())


def through_zenoh(directory: Path, n: int) -> float:
    with Bus("bench", BusConfig()) as bus:
        recorder = Recorder(bus)
        acks = AckWaiter(bus)
        bus.publish(msg.EVENT, msg.to_dict(msg.EventMessage("bench", "started", "bench", time.time_ns(),
                                                            directory=str(directory))))
        start = time.perf_counter()
        for i in range(n):
            m = measurement(i)
            bus.publish(msg.MEASUREMENT, msg.to_dict(m))
            if not acks.wait(m.key, 5.0):
                raise RuntimeError(f"no ack for {m.key}")
        elapsed = time.perf_counter() - start
        recorder.close()
    return n / elapsed


def straight(directory: Path, n: int, durable: bool) -> float:
    with SegmentWriter.create_next(directory / "log") as writer:
        start = time.perf_counter()
        for i in range(n):
            writer.write("kincell/bench/tracker/measurement", msg.to_dict(measurement(i)), time.time_ns(),
                         durable=durable, schema_name=msg.schema_name(msg.MeasurementMessage),
                         schema=msg.schema_of(msg.MeasurementMessage))
        return n / (time.perf_counter() - start)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=2000)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp)
        rates = {"durable writes, no bus (baseline)": straight(base / "a", args.n, True),
                 "Zenoh -> recorder -> fsync -> ack, one at a time": through_zenoh(base / "b", args.n),
                 "buffered writes, no fsync": straight(base / "c", args.n, False)}
    baseline = next(iter(rates.values()))
    table = Table(title=f"kincell recorder benchmark ({args.n} measurements of ~500 bytes)")
    for col in ("path", "messages/s", "ratio to baseline"):
        table.add_column(col)
    for name, rate in rates.items():
        table.add_row(name, f"{rate:,.0f}", f"{rate / baseline:.2f}")
    Console().print(table)


if __name__ == "__main__":
    main()
