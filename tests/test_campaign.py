"""Whole campaigns as a user runs them: real ``cell`` processes, real Zenoh, real MCAP on disk.

What this proves (the issue's "Must show"):

1. A campaign SIGKILLed at random instants and resumed (``cell resume``, itself killed again)
   ends with a measurements.csv byte-identical to an uninterrupted run of the same plan and
   seed: nothing lost, nothing measured twice. Every run leaves its own segment (NNNN order),
   and every segment is complete or made complete by ``cell mcap recover``.
2. ``cell resume`` refuses a campaign whose frozen plan was edited (exit 2, names the plan) and
   touches none of its segments.
3. Every segment of a clean run opens with mcap's own ``make_reader`` and has a summary; the
   Foxglove topics carry the exact Foxglove schema names and validate against Foxglove's own
   JSON schemas (found by ``tests/conftest.py``); every kincell.* channel validates against the
   JSON schema stored in the channel.
4. The recorder as its own process (``cell record``), SIGKILLed mid-campaign and restarted: the
   sequencer waits for it and loses nothing.

Kill instants: the plan is first run uninterrupted at the same time scale, which gives T, the
time from "segment exists" to exit. The kill instants are drawn uniformly over [0, 0.85 T) and
sorted: the campaign's k-th run is killed once it is that far into the campaign, counting what
the earlier runs measured (a point the campaign has already passed kills the run just after it
opened its segment). ``KINCELL_TEST_SEED`` replays a failing draw.
"""
from __future__ import annotations

import json
import random
import shutil
import signal
import threading
import time
from pathlib import Path

import pytest
import yaml

from cell.record.segment_reader import list_segments, read_segment
from support import (
    FULL, KILL_TIME_SCALE, N_SMRS, QUICK, RUN_TIMEOUT_S, Procs, Timed, free_port, kill,
    kill_resume_until_finished, plan_keys, random_seed, recorded_measurements, segment_names, snapshot,
    stderr_of, timed_run, wait_until,
)

FOXGLOVE_TOPICS = {"tf": "foxglove.FrameTransforms", "scene": "foxglove.SceneUpdate",
                   "log": "foxglove.Log"}


# ------------------------------------------------------------------------------------ campaign files

def csv_keys(path: Path) -> list[tuple[int, int]]:
    lines = path.read_text(encoding="utf-8").splitlines()
    assert lines[0].startswith("pose,smr,q1,"), lines[0]
    return [(int(r.split(",")[0]), int(r.split(",")[1])) for r in lines[1:] if r]


def assert_same_measurements(campaign: Path, reference: Path, plan: Path) -> None:
    """Nothing lost, nothing twice, and the same values as the uninterrupted run."""
    got, want = campaign / "measurements.csv", reference / "measurements.csv"
    keys = csv_keys(got)
    assert len(keys) == len(set(keys)), "a (pose, smr) appears twice in measurements.csv"
    assert set(keys) == plan_keys(plan), "measurements.csv does not hold every (pose, smr) of the plan"
    if got.read_bytes() != want.read_bytes():
        # byte identity is expected; if it fails, say which row differs
        a, b = got.read_text().splitlines(), want.read_text().splitlines()
        diff = next((i, x, y) for i, (x, y) in enumerate(zip(a, b)) if x != y) if len(a) == len(b) else len(a)
        pytest.fail(f"measurements.csv differs from the uninterrupted run: {diff}")


def assert_segments_readable(campaign: Path, procs: Procs, scratch: Path) -> dict[str, str]:
    """Each segment is complete (make_reader opens it, summary present) or ``cell mcap recover``
    makes it so without losing a message. Works on a copy: the campaign stays as it was.
    Returns {segment: "complete" | "recovered"}."""
    from mcap.reader import make_reader
    copy = scratch / "recovered-log"
    shutil.copytree(campaign / "log", copy)
    outcome = {}
    for path in list_segments(copy):
        before = read_segment(path)
        if before.complete:
            outcome[path.name] = "complete"
        else:
            rc, err = procs.run(f"recover-{path.stem}", "mcap", "recover", path, timeout=120)
            assert rc == 0, f"cell mcap recover {path.name} exited {rc}: {err}"
            outcome[path.name] = "recovered"
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            assert summary is not None, f"{path.name}: no summary after recovery"
            n = sum(1 for _ in reader.iter_messages())
        assert n == len(before.messages), f"{path.name}: {n} messages readable, {len(before.messages)} before"
    return outcome


# ------------------------------------------------------------------------------------ the reference run

@pytest.fixture(scope="module")
def quick_reference(tmp_path_factory) -> Timed:
    """The quick plan run once uninterrupted (default seed, in-process recorder)."""
    base = tmp_path_factory.mktemp("quick-reference")
    p = Procs(base / "proc-logs")
    try:
        return timed_run(p, QUICK, base / "campaign")
    finally:
        p.close()


# ------------------------------------------------------------------------------------ 1. kill and resume

def check_kill_resume(procs: Procs, tmp_path: Path, plan: Path, reference: Timed, kills: int) -> None:
    rng = random.Random(random_seed())
    campaign = tmp_path / "D"
    history = kill_resume_until_finished(procs, plan, campaign, reference, kills, rng)
    print("runs:", history.runs)
    assert sum(1 for r in history.runs if r.get("killed")) == kills
    # one segment per run, 0001 .. NNNN
    names = segment_names(campaign)
    assert names == [f"{i:04d}.mcap" for i in range(1, len(history.runs) + 1)], names
    # nothing twice even in the raw record: a reading in any segment is never re-measured
    raw = recorded_measurements(campaign)
    twice = sorted({k for k in raw if raw.count(k) > 1})
    assert not twice, f"measured twice across segments: {twice}"
    assert_same_measurements(campaign, reference.directory, plan)
    outcome = assert_segments_readable(campaign, procs, tmp_path)
    assert outcome[names[-1]] == "complete", "the finishing run must close its segment cleanly"
    print("segments:", outcome)


def test_resume_after_sigkill_loses_nothing(procs, tmp_path, quick_reference):
    check_kill_resume(procs, tmp_path, QUICK, quick_reference, kills=3)


@pytest.mark.slow
def test_resume_after_many_sigkills_full_plan(procs, tmp_path):
    reference = timed_run(procs, FULL, tmp_path / "reference")
    check_kill_resume(procs, tmp_path, FULL, reference, kills=10)


# ------------------------------------------------------------------------------------ 2. changed plan

@pytest.mark.parametrize("when", ["after_readings", "before_any_reading"])
def test_resume_refuses_a_changed_plan(procs, tmp_path, when):
    """Killed with readings on disk, or so early that its segment holds no message yet (only the
    metadata it fsyncs on opening): either way the record names the plan it was started with."""
    campaign = tmp_path / "D"
    # before_any_reading: a long dwell keeps the first reading ~0.5 s away from the segment's start
    dwell = ["--dwell", 100] if when == "before_any_reading" else []
    proc = procs.start("partial", "run", QUICK, "--campaign", campaign, "--no-solve",
                       "--time-scale", KILL_TIME_SCALE, *dwell)

    def some_readings() -> bool:
        return len(set(recorded_measurements(campaign))) >= 2 * N_SMRS

    def segment_opened() -> bool:
        segments = list_segments(campaign / "log")
        return bool(segments) and bool(read_segment(segments[0]).metadata)
    ready = some_readings if when == "after_readings" else segment_opened
    assert wait_until(ready, RUN_TIMEOUT_S, proc, poll_s=0.01), stderr_of(proc)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    kill(proc)
    if when == "before_any_reading":
        assert not recorded_measurements(campaign), "killed too late for this case"

    plan_path = campaign / "plan.yaml"
    doc = yaml.safe_load(plan_path.read_text(encoding="utf-8"))
    doc["configurations"][4]["joints"][2] = round(doc["configurations"][4]["joints"][2] + 1.0, 3)
    plan_path.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    log_before = snapshot(campaign / "log")
    assert log_before

    rc, err = procs.run("resume-changed", "resume", campaign, "--no-solve")
    assert rc == 2, f"exit {rc}: {err}"
    assert "plan.yaml" in err and "plan" in err.lower(), err
    assert str(plan_path) in err.replace("\n", ""), f"the message should name {plan_path}: {err}"
    assert snapshot(campaign / "log") == log_before, "a refused resume changed the segments"


# ------------------------------------------------------------------------------------ 3. MCAP + Foxglove

def test_clean_run_segments_are_valid_mcap_with_foxglove_schemas(solved_campaign, foxglove_schemas):
    jsonschema = pytest.importorskip("jsonschema")
    from mcap.reader import make_reader
    foxglove = {name: foxglove_schemas.load(name) for name in FOXGLOVE_TOPICS.values()}
    validators = {name: jsonschema.validators.validator_for(s)(s) for name, s in foxglove.items()}

    campaign = solved_campaign          # `cell run QUICK`, with the solve, exited 0 "finished"
    assert (campaign / "calibration.yaml").is_file()
    segments = list_segments(campaign / "log")
    assert segments

    seen: dict[str, int] = {}
    for path in segments:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            assert summary is not None, f"{path.name}: no summary"
            assert summary.statistics is not None and summary.statistics.message_count > 0
            stored: dict[int, object] = {}
            for schema, channel, message in reader.iter_messages():
                assert channel.message_encoding == "json", channel
                assert schema is not None and schema.encoding == "jsonschema", (channel.topic, schema)
                payload = json.loads(message.data)
                suffix = channel.topic.split("/", 2)[2]
                assert channel.topic == f"kincell/sim/{suffix}", channel.topic
                seen[suffix] = seen.get(suffix, 0) + 1
                if suffix in FOXGLOVE_TOPICS:
                    assert schema.name == FOXGLOVE_TOPICS[suffix], (channel.topic, schema.name)
                    errors = sorted(validators[schema.name].iter_errors(payload), key=str)
                    assert not errors, f"{channel.topic}: {errors[0].message} at {list(errors[0].path)}"
                else:
                    assert schema.name.startswith("kincell."), (channel.topic, schema.name)
                    if schema.id not in stored:
                        own = json.loads(schema.data)
                        stored[schema.id] = jsonschema.validators.validator_for(own)(own)
                    errors = list(stored[schema.id].iter_errors(payload))
                    assert not errors, f"{channel.topic} ({schema.name}): {errors[0].message}"
        # the summary counts what the file holds
        assert sum(summary.statistics.channel_message_counts.values()) == summary.statistics.message_count
    for suffix in (*FOXGLOVE_TOPICS, "tracker/measurement", "campaign/event", "robot/joints",
                   "campaign/progress"):
        assert seen.get(suffix), f"no message on kincell/sim/{suffix}: {seen}"
    assert seen["tracker/measurement"] == len(plan_keys(QUICK))


# ------------------------------------------------------------------------------------ 4. separate recorder

class Observer:
    """A Zenoh peer of the cell, from the test process: what the sequencer publishes, when."""

    def __init__(self, cell: str, endpoint: str) -> None:
        from cell.record.bus import Bus, BusConfig
        self.lock = threading.Lock()
        self.samples: list[tuple[float, str, dict]] = []
        self.bus = Bus(cell, BusConfig(mode="peer", connect=(endpoint,)))
        self.bus.subscribe("**", self._on)

    def _on(self, key: str, message: dict) -> None:
        with self.lock:
            self.samples.append((time.monotonic(), key.split("/", 2)[2], message))

    def between(self, t0: float, t1: float) -> list[tuple[float, str, dict]]:
        with self.lock:
            return [s for s in self.samples if t0 <= s[0] <= t1]

    def close(self) -> None:
        self.bus.close()


def durable_key(topic: str, message: dict) -> str | None:
    if topic == "tracker/measurement":
        return f"{message['pose']}/{message['smr']}"
    if topic == "campaign/event" and message.get("kind") in ("pose_done", "pose_skipped", "smr_failed",
                                                             "smr_skipped", "robot_fault"):
        return f"e/{message['kind']}/{message.get('pose')}/{message.get('smr')}/{message.get('attempt')}"
    return None


def test_separate_recorder_killed_and_restarted_loses_nothing(procs, tmp_path, quick_reference):
    endpoint = f"unixsock-stream/{tmp_path}/c.sock"      # a port would need credentials and an ACL
    cell = "rectest"
    cell_yaml, rec_yaml = tmp_path / "cell.yaml", tmp_path / "rec.yaml"
    cell_yaml.write_text(yaml.safe_dump({"cell": cell, "recorder": {"in_process": False},
                                         "bus": {"mode": "peer", "listen": [endpoint]}}))
    rec_yaml.write_text(yaml.safe_dump({"cell": cell, "recorder": {"root": str(tmp_path)},
                                        "bus": {"mode": "peer", "connect": [endpoint]}}))
    campaign = tmp_path / "D"
    total_readings = len(plan_keys(QUICK))

    recorder1 = procs.start("record1", "record", "--config", rec_yaml)
    assert wait_until(lambda: "recording" in stderr_of(recorder1), 60, recorder1), stderr_of(recorder1)
    run = procs.start("run", "run", QUICK, "--campaign", campaign, "--config", cell_yaml, "--no-solve",
                      "--time-scale", KILL_TIME_SCALE)
    observer = None
    try:
        # an observer on the cell's bus, to see what the sequencer does while nobody records
        assert wait_until(lambda: bool(segment_names(campaign)), 60, run), stderr_of(run)
        observer = Observer(cell, endpoint)

        def readings() -> int:
            return len(set(recorded_measurements(campaign)))
        assert wait_until(lambda: readings() >= total_readings // 3, 60, run, poll_s=0.02), stderr_of(run)
        assert run.poll() is None, "the campaign ended before the recorder could be killed"
        kill(recorder1)
        t_kill = time.monotonic()
        on_disk = readings()
        time.sleep(1.0)
        assert run.poll() is None, f"the sequencer did not wait for the recorder: {stderr_of(run)}"
        assert readings() == on_disk, "something wrote the record while no recorder ran"
        recorder2 = procs.start("record2", "record", "--config", rec_yaml)
        # until the new recorder has subscribed, nothing can acknowledge anything
        assert wait_until(lambda: "recording" in stderr_of(recorder2), 60, recorder2), stderr_of(recorder2)
        t_back = time.monotonic()
        rc = run.wait(timeout=RUN_TIMEOUT_S)
        err = stderr_of(run)
        assert rc == 0 and "finished" in err, f"cell run exited {rc}: {err}"

        # the observer heard the sequencer (so the window below is not vacuous by deafness)
        assert observer.between(0.0, t_kill), "the observer heard nothing from the cell"
        # while nobody recorded, the sequencer held on to (at most) the configuration in hand: its
        # acks are pipelined (cell.sequencer), so the tracker may measure that configuration's
        # remaining SMRs, but the sequencer repeats them, announces itself, takes no reading of
        # another configuration and finishes no pose
        window = observer.between(t_kill + 0.5, t_back)
        pending = {k for _, topic, m in window if (k := durable_key(topic, m))}
        print(f"recorder away {t_back - t_kill:.2f} s; heard {len(window)} messages, durable keys "
              f"{sorted(pending)}, kinds {sorted({m.get('kind') for _, t, m in window if t == 'campaign/event'})}")
        in_hand = {k.split("/")[2] if k.startswith("e/") else k.split("/")[0] for k in pending}    # their poses
        assert len(in_hand) <= 1, f"the sequencer went on without acks: {sorted(pending)}"
        assert not [m for _, topic, m in window if topic == "campaign/progress"], \
            "a configuration was counted done while no recorder acknowledged"
        assert not [m for _, topic, m in window if topic == "robot/joints"], \
            "the robot moved on while no recorder acknowledged"

        recorder2.send_signal(signal.SIGTERM)
        assert recorder2.wait(timeout=30) == 0, stderr_of(recorder2)
    finally:
        if observer is not None:
            observer.close()

    names = segment_names(campaign)
    assert len(names) >= 2, names
    assert_same_measurements(campaign, quick_reference.directory, QUICK)
    outcome = assert_segments_readable(campaign, procs, tmp_path)
    assert outcome[names[0]] == "recovered", f"the killed recorder's segment: {outcome}"
    assert outcome[names[-1]] == "complete", outcome


# ------------------------------------------------------------------------------------ 5. refusals and kills said

def test_refused_resume_of_a_finished_campaign_changes_nothing(procs, tmp_path, quick_reference):
    """A resume refused because the campaign finished leaves every file as it was, the lock
    file included (it used to be rewritten with the refused process's pid)."""
    campaign = tmp_path / "finished"
    shutil.copytree(quick_reference.directory, campaign)
    before = snapshot(campaign)
    assert "campaign.lock" in before
    rc, err = procs.run("resume-finished", "resume", campaign, "--no-solve")
    assert rc == 2 and "has finished" in err, f"exit {rc}: {err}"
    assert snapshot(campaign) == before, "a refused resume changed the campaign"


def test_solve_of_a_finished_campaign_with_a_cut_record_says_what_is_missing(procs, tmp_path, quick_reference):
    """campaign.yaml says finished, but its segment was cut: the refusal says the record is
    missing readings, not 'has not finished measuring (state: finished)'."""
    campaign = tmp_path / "cut"
    shutil.copytree(quick_reference.directory, campaign)
    segment = list_segments(campaign / "log")[-1]
    segment.write_bytes(segment.read_bytes()[: segment.stat().st_size * 2 // 3])
    rc, err = procs.run("solve-cut", "solve", campaign)
    assert rc == 2, f"exit {rc}: {err}"
    err = " ".join(err.split())
    assert "(state: finished)" not in err, err
    assert "campaign.yaml says finished" in err and "missing readings" in err and "cell resume" in err, err


def test_resume_after_a_sigkill_says_so_and_the_report_lists_the_killed_run(procs, tmp_path, quick_reference):
    """The kill is not silent: resume prints that it repaired the cut segment, its resumed event
    says how much was done, and the report's identity lists the killed run as interrupted."""
    from cell.identity import read_identity
    campaign = tmp_path / "K"
    proc = procs.start("run-killed", "run", QUICK, "--campaign", campaign,      # solved and reported at the end
                       "--time-scale", KILL_TIME_SCALE)
    assert wait_until(lambda: len(set(recorded_measurements(campaign))) >= 4 * N_SMRS, RUN_TIMEOUT_S, proc,
                      poll_s=0.01), stderr_of(proc)
    assert proc.poll() is None, "the run ended before it could be killed"
    kill(proc)
    assert not read_segment(list_segments(campaign / "log")[0]).complete
    rc, err = procs.run("resume-after-kill", "resume", campaign, "--time-scale", 0)
    assert rc == 0, err
    flat = " ".join(err.split())
    assert "0001.mcap was cut short" in flat and ".damaged" in flat, err      # said, not silent
    resumed = [m.message["detail"] for m in read_segment(list_segments(campaign / "log")[1]).messages
               if m.topic.endswith("/campaign/event") and m.message.get("kind") == "resumed"]
    assert len(resumed) == 1 and resumed[0].endswith("of 30 configurations done"), resumed
    assert not resumed[0].startswith("30 of"), resumed
    ident = read_identity(campaign)
    incidents = ident.incidents
    assert len(ident.ran_by) == 1 and ident.ran_by[0].startswith("kincell "), ident.ran_by   # both runs', once
    killed = [i for i in incidents if i.kind == "interrupted"]
    assert len(killed) == 1 and "0001.mcap" in killed[0].detail, incidents
    assert "interrupted" in (campaign / "report" / "index.html").read_text(encoding="utf-8")
