"""Record integrity on a real quick campaign: single bytes changed at random offsets of complete
and of cut segments. Every change that lands in a durable record (a sealed message or its seal)
is detected and located, nothing damaged reaches measurements.csv, and ``cell resume`` measures
exactly the damaged records again: measurements.csv then equals an undisturbed run's.

Offsets are drawn half uniformly over the file, half into the digits of an ``xyz_mm`` (a change
that leaves valid JSON, so only the seal can catch it). ``KINCELL_TEST_SEED`` replays a run.
"""
from __future__ import annotations

import io
import os
import random
import re
import shutil
import struct
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from cell.campaign import CampaignStore
from cell.config import load_config
from cell.record.seals import SEAL_CHANNEL_KEY, SEAL_RECORD
from cell.record.segment_reader import list_segments, read_segment
from cell.record.segment_writer import SegmentWriter
from cell.record.recovery import recover_segment
from cell.runner import RunOptions, resume_store, run_campaign
from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Metadata
from support import REPO

SEED = int(os.environ.get("KINCELL_TEST_SEED", time.time_ns() % 1_000_000))
FAST_CHANGES = 20
SLOW_CHANGES = 100


@dataclass(frozen=True)
class Rec:
    """A top-level record of the undamaged file, parsed independently of the reader under test."""

    opcode: int
    start: int
    end: int
    durable: bool          # a message on a sealed channel, or a seal record
    seals: int | None = None   # for a seal record: start of the record it seals


def framing(data: bytes) -> list[Rec]:
    """Every record of an undamaged segment, marking the durable ones (sealed message, seal)."""
    out: list[Rec] = []
    sealed_channels: set[int] = set()
    pos, pending_seal = 8, None
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        end = pos + 9 + length
        if end > len(data):
            break
        content = data[pos + 9:end]
        durable = False
        if opcode == 0x04:
            channel = Channel.read(ReadDataStream(io.BytesIO(content)))
            if SEAL_CHANNEL_KEY in channel.metadata:
                sealed_channels.add(channel.id)
        elif opcode == 0x0C and Metadata.read(ReadDataStream(io.BytesIO(content))).name == SEAL_RECORD:
            durable, pending_seal = True, len(out)
        elif opcode == 0x05:
            durable = struct.unpack_from("<H", content)[0] in sealed_channels
        if pending_seal is not None and opcode in (0x05, 0x0C) and pending_seal != len(out):
            out[pending_seal] = Rec(0x0C, out[pending_seal].start, out[pending_seal].end, True, pos)
            pending_seal = None
        out.append(Rec(opcode, pos, end, durable))
        pos = end
    return out


def sealed_target(records: list[Rec], offset: int) -> Rec | None:
    """The durable record whose bytes hold ``offset``, as the record the damage must be reported at:
    a changed seal damages the record it seals. A seal whose record the cut took vouches for
    nothing read, so a change in it is no target (SEED=611278 changed a digit of such a seal and
    required it found: nothing can check a seal without its record, and nothing relies on it)."""
    for r in records:
        if r.start <= offset < r.end and r.durable:
            if r.opcode == 0x0C and r.seals is None:
                return None
            return next(x for x in records if x.start == r.seals) if r.seals is not None else r
    return None


@pytest.fixture
def reference(finished_campaign: Path) -> Path:
    """``cell run QUICK --no-solve`` (exit 0), shared: a test damages copies of it."""
    assert len(list_segments(finished_campaign / "log")) == 1
    return finished_campaign


def pick_offset(rng: random.Random, data: bytes) -> int:
    if rng.random() < 0.5:
        digits = [m.start() for m in re.finditer(rb'"xyz_mm":\[[-0-9.e,]+\]', data)]
        start = rng.choice(digits)
        span = data[start:data.index(b"]", start)]
        candidates = [start + i for i, b in enumerate(span) if 0x30 <= b <= 0x39]
        return rng.choice(candidates)
    return rng.randrange(8, len(data))


def change(rng: random.Random, data: bytes, offset: int) -> bytes:
    old = data[offset]
    if 0x30 <= old <= 0x39:
        new = rng.choice([d for d in b"0123456789" if d != old])
    else:
        new = (old + rng.randrange(1, 256)) % 256
    return data[:offset] + bytes([new]) + data[offset + 1:]


def check_one_change(reference: Path, scratch: Path, rng: random.Random, n: int) -> bool:
    """One change, checked end to end; True if it landed in a durable record."""
    original = (reference / "log" / "0001.mcap").read_bytes()
    cut_mode = n % 2 == 1
    data = original[: rng.randrange(len(original) // 3, len(original))] if cut_mode else original
    offset = pick_offset(rng, data)
    damaged = change(rng, data, offset)
    records = framing(data)
    target = sealed_target(records, offset)
    note = f"SEED={SEED} change {n}: {'cut at ' + str(len(data)) if cut_mode else 'complete'}, " \
           f"byte {offset} {data[offset]:#04x}->{damaged[offset]:#04x}, in record {target}"

    campaign = scratch / f"c{n}"
    shutil.copytree(reference, campaign, ignore=shutil.ignore_patterns("measurements.csv"))
    segment = campaign / "log" / "0001.mcap"
    segment.write_bytes(damaged)
    contents = read_segment(segment)
    if target is not None:
        # detected and located: at the record; or at a damaged record before it whose garbled
        # length swallowed it (left out with it); or the reading stops before it. That nothing
        # changed reaches the record is checked below, reading by reading.
        assert any(d.offset <= target.start for d in contents.damaged) or contents.readable_bytes <= target.start, \
            (note, contents.damaged, contents.error, contents.readable_bytes)
        assert not contents.complete, note
    # nothing damaged reaches the record (every reading read is the reference's), nor the export
    store = CampaignStore(campaign)
    plan = store.plan()
    truth = CampaignStore(reference).record(plan).readings
    record = store.record(plan)
    assert all(truth[k] == r for k, r in record.readings.items()), note
    if record.readings:
        store.export_measurements(plan, record)
        rows = set((campaign / "measurements.csv").read_text().splitlines())
        assert rows <= set((reference / "measurements.csv").read_text().splitlines()), note
    # resume measures the rest again (the damaged records included): the undisturbed run's result
    missing = set(truth) - set(record.readings)
    if record.finished:            # the change missed every durable record: nothing to measure
        assert target is None and not missing and not record.damaged, note
        assert measured(campaign) == measured(reference), note
        shutil.rmtree(campaign)
        return False
    result = run_campaign(resume_store(campaign), load_config(None), RunOptions(solve=False), resumed=True)
    assert result.state == "finished", (note, result.detail)
    assert measured(campaign) == measured(reference), note
    remeasured = {k for p in list_segments(campaign / "log")[1:] for k in _readings(p)}
    assert remeasured == missing, note
    assert store.record(plan).finished, note         # the damage listed still, measured again since
    shutil.rmtree(campaign)
    return target is not None


def measured(campaign: Path) -> list[str]:
    """measurements.csv without its prediction_error_mm column: the sequencer's aim when a
    reading was taken, which for a reading measured again at the end of a resumed run is the
    better model's, not a property of the measurement."""
    lines = (campaign / "measurements.csv").read_text().splitlines()
    assert lines[0].endswith(",prediction_error_mm")
    return [line.rsplit(",", 1)[0] for line in lines]


def _readings(path: Path) -> set[tuple[int, int]]:
    return {(m.message["pose"], m.message["smr"]) for m in read_segment(path).messages
            if m.topic.endswith("/tracker/measurement")}


def test_random_byte_changes_are_detected_and_remeasured(reference: Path, tmp_path: Path) -> None:
    rng = random.Random(SEED)
    hits = sum(check_one_change(reference, tmp_path, rng, n) for n in range(FAST_CHANGES))
    assert hits >= FAST_CHANGES // 3, f"SEED={SEED}: only {hits} changes hit a durable record"


@pytest.mark.slow
def test_a_hundred_random_byte_changes_are_detected_and_remeasured(reference: Path, tmp_path: Path) -> None:
    rng = random.Random(SEED + 1)
    hits = sum(check_one_change(reference, tmp_path, rng, n) for n in range(SLOW_CHANGES))
    assert hits >= SLOW_CHANGES // 3, f"SEED={SEED}: only {hits} changes hit a durable record"


# ------------------------------------------------------------ removal, reordering, old segments

T0 = 1_700_000_000_000_000_000


def sealed_segment(path: Path, n: int = 6) -> list[Rec]:
    with SegmentWriter(path, flush_interval_s=None, metadata={"campaign": {"plan_fingerprint": "f"}}) as w:
        for i in range(n):
            w.write("kincell/c/tracker/measurement", {"pose": i, "smr": 1, "xyz_mm": [1.5 * i, 2, 3]},
                    T0 + i, durable=True, schema_name="m", schema={"type": "object"})
            w.write("kincell/c/tf", {"i": i}, T0 + i, schema_name="t", schema={"type": "object"})
    return framing(path.read_bytes())


def pairs(records: list[Rec]) -> list[tuple[int, int]]:
    """(start of the seal, end of its message) of every sealed message."""
    return [(r.start, nxt.end) for r, nxt in zip(records, records[1:]) if r.seals is not None
            and nxt.opcode == 0x05]


def test_a_removed_sealed_record_is_reported_missing(tmp_path: Path) -> None:
    path = tmp_path / "0001.mcap"
    records = sealed_segment(path)
    data = path.read_bytes()
    start, end = pairs(records)[2]                 # pose 2: seal and message cut out cleanly
    path.write_bytes(data[:start] + data[end:])
    c = read_segment(path)
    assert [m.message["pose"] for m in c.messages if "pose" in m.message] == [0, 1, 3, 4, 5]
    [gap] = c.damaged
    after = next(r.start for r in framing(path.read_bytes()) if r.opcode == 0x05 and r.durable and r.start > start)
    assert "missing" in gap.problem and gap.seq == 4 and gap.offset == after   # at the next one; metadata is seq 1
    assert not c.complete


@pytest.mark.parametrize("where", ["inside its record", "right after the seal"])
def test_a_changed_seal_whose_record_was_cut_harms_nothing(tmp_path: Path, where: str) -> None:
    """A segment cut before the record a seal seals came whole: with a digit of that seal changed
    or not, the records before it read, nothing is reported damaged (there is nothing the seal
    vouches for), and the reading ends as a cut, the seal its last whole record."""
    path = tmp_path / "0001.mcap"
    start, end = pairs(sealed_segment(path))[2]
    data = path.read_bytes()
    seal_end = next(r.end for r in framing(data) if r.start == start)
    cut = data[:end - 5] if where == "inside its record" else data[:seal_end]
    digit = next(i for i in range(seal_end - 1, start, -1) if 0x30 <= cut[i] <= 0x38)   # of its digest
    for segment in (cut, cut[:digit] + bytes([cut[digit] + 1]) + cut[digit + 1:]):
        path.write_bytes(segment)
        c = read_segment(path)
        assert c.readable_bytes == seal_end and not c.complete and not c.damaged, (where, c)
        assert [m.message["pose"] for m in c.messages if "pose" in m.message] == [0, 1]


def test_swapped_sealed_records_are_reported_out_of_order(tmp_path: Path) -> None:
    path = tmp_path / "0001.mcap"
    records = sealed_segment(path)
    data = path.read_bytes()
    (a0, a1), (b0, b1) = pairs(records)[1], pairs(records)[2]
    assert a1 <= b0
    path.write_bytes(data[:a0] + data[b0:b1] + data[a1:b0] + data[a0:a1] + data[b1:])
    c = read_segment(path)
    poses = [m.message["pose"] for m in c.messages if "pose" in m.message]
    assert 1 not in poses and poses == [0, 2, 3, 4, 5]
    assert any("out of order" in d.problem and d.pose == 1 for d in c.damaged), c.damaged


def test_a_changed_channel_encoding_is_damage_not_a_foreign_file(tmp_path: Path) -> None:
    """One byte of a channel record's encoding ("json" -> "j4on") made the whole segment
    unreadable (refused as not JSON; the slow random test above found it); its messages are
    now left out as damage, durable where the channel is sealed, and the rest still reads."""
    path = tmp_path / "0001.mcap"
    sealed_segment(path)
    data = path.read_bytes()
    for topic, durable, left in ((b"kincell/c/tf", False, 6), (b"kincell/c/tracker/measurement", True, 0)):
        at = data.index(b"json", data.index(topic))
        path.write_bytes(data[:at] + b"j4on" + data[at + 4:])
        c = read_segment(path)
        damaged = [d for d in c.damaged if "channel record is damaged" in d.problem]
        assert len(damaged) == 6 and all(d.durable is durable for d in damaged), c.damaged
        assert sum("pose" in m.message for m in c.messages) == left
        assert len(c.messages) == 6 and not c.complete


def test_recovery_keeps_only_verified_records_and_remembers_the_damage(tmp_path: Path) -> None:
    path = tmp_path / "0001.mcap"
    sealed_segment(path)
    data = path.read_bytes()
    at = data.index(b'"xyz_mm":[4.5') + len(b'"xyz_mm":[')
    path.write_bytes(data[:at] + b"9" + data[at + 1:])            # pose 3's x: 4.5 -> 9.5
    c = read_segment(path)
    assert [(d.pose, d.smr) for d in c.damaged] == [(3, 1)] and "does not match its seal" in c.damaged[0].problem
    report = recover_segment(path)
    assert report.action == "recovered" and [d.pose for d in report.damaged] == [3]
    again = read_segment(path)
    assert again.complete and [d.pose for d in again.damaged] == [3]   # still listed after recovery
    assert [m.message["pose"] for m in again.messages if "pose" in m.message] == [0, 1, 2, 4, 5]
    assert recover_segment(path).nothing_to_do


def test_a_segment_without_seals_is_read_unverified(tmp_path: Path) -> None:
    from mcap.writer import Writer
    from cell.record import messages as msg
    from cell.record.codec import encode_json
    log = tmp_path / "log"
    log.mkdir()
    with open(log / "0001.mcap", "wb") as f:           # as written before seals existed
        w = Writer(f, use_chunking=False, enable_data_crcs=True)
        w.start(profile="", library="kincell.mcaplog")
        sid = w.register_schema("kincell.MeasurementMessage", "jsonschema", b"{}")
        cid = w.register_channel("kincell/c/tracker/measurement", "json", sid)
        reading = msg.MeasurementMessage("c", 1, 1, 1, [0.0] * 6, [1.0, 2.0, 3.0], 0.01, [1.0, 2.0, 3.0],
                                         0.0, 5.0, 1.0, T0)
        w.add_message(cid, T0, encode_json(msg.to_dict(reading)), T0)
        w.finish()
    c = read_segment(log / "0001.mcap")
    assert c.complete and not c.sealed and len(c.messages) == 1 and not c.damaged
    from cell.campaign import read_record
    record = read_record(log, 3)
    assert record.unverified_segments == ["0001.mcap"] and (1, 1) in record.readings


def test_cell_resume_and_the_report_list_a_damaged_reading(reference: Path, tmp_path: Path) -> None:
    """One digit of a reading changed (1616.61 -> 1916.61 in the issue): `cell resume` says which
    record it left out, measures it again, and the report lists it."""
    campaign = tmp_path / "campaign"
    shutil.copytree(reference, campaign, ignore=shutil.ignore_patterns("measurements.csv"))
    segment = campaign / "log" / "0001.mcap"
    data = segment.read_bytes()
    at = data.index(b'"xyz_mm":[', len(data) // 2) + len(b'"xyz_mm":[') + 1
    segment.write_bytes(change(random.Random(SEED), data, at))
    [damaged] = CampaignStore(campaign).record().damaged
    out = subprocess.run([sys.executable, "-m", "cell.cli", "resume", str(campaign)], cwd=REPO,
                         capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr
    assert "1 damaged record(s)" in out.stderr and damaged.describe() in out.stderr, out.stderr
    assert f"pose {damaged.pose} SMR {damaged.smr}" in damaged.describe()
    assert measured(campaign) == measured(reference)
    # the campaign keeps its intent (--no-solve): solve it, then its report lists the damage
    for command in ("solve", "report"):
        done = subprocess.run([sys.executable, "-m", "cell.cli", command, str(campaign)], cwd=REPO,
                              capture_output=True, text=True, timeout=180)
        assert done.returncode == 0, done.stderr
    page = (campaign / "report" / "index.html").read_text()
    assert "Damaged records" in page and f"configuration {damaged.pose} SMR {damaged.smr}" in page


def test_cell_mcap_recover_keeps_verified_records_and_prints_the_damaged(tmp_path: Path) -> None:
    path = tmp_path / "0001.mcap"
    sealed_segment(path)
    data = path.read_bytes()
    at = data.index(b'"xyz_mm":[3.0') + len(b'"xyz_mm":[')
    path.write_bytes(data[:at] + b"7" + data[at + 1:])            # pose 2's x: 3.0 -> 7.0
    out = subprocess.run([sys.executable, "-m", "cell.cli", "mcap", "recover", str(path)], cwd=REPO,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "1 damaged record(s)" in out.stderr and "pose 2 SMR 1" in out.stderr, out.stderr
    assert (tmp_path / "0001.mcap.damaged").read_bytes() != data         # the original, as found
    poses = [m.message["pose"] for m in read_segment(path).messages if "pose" in m.message]
    assert poses == [0, 1, 3, 4, 5]
