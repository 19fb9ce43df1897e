"""A hostile local process on a cell's Zenoh bus, for tests/test_attacks.py (run as a script).

    python tests/attacker.py ENDPOINT CELL CAMPAIGN MODE [--user U --password-file F]

MODE ``burst``: 10,000 puts of ~100 bytes, then 1,000 of ~10 kB, on every key a client of the
default daemon may put on, round after round until killed. MODE ``forge``: plausible lies, in a
loop until killed: a reading for every (pose, SMR) of the plan, readings for a pose not in the
plan and with ``"smr": "x"``, announcements naming another directory, a forged ``finished``,
``smr_skipped``, ``recorder_error`` and an ack for every key. It prints ``ready`` once its
session is open and counts what it sent on stderr.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import zenoh

KEYS = ("robot/joints", "tracker/measurement", "campaign/event", "campaign/progress", "recorder/ack",
        "log", "tf", "scene", "alive", "robot/status", "tracker/status")
POSES = range(1, 31)       # the quick plan's configuration ids are within these
SMRS = (1, 2, 3)


def forged_reading(campaign: str, pose: object, smr: object) -> dict:
    return {"campaign": campaign, "pose": pose, "smr": smr, "attempt": 0,
            "joints_deg": [0.0] * 6, "xyz_mm": [1.0, 2.0, 3.0], "sigma_mm": 0.01,
            "predicted_mm": [1.0, 2.0, 3.0], "prediction_error_mm": 0.0, "search_radius_mm": 5.0,
            "duration_s": 1.0, "timestamp_ns": time.time_ns()}


def event(campaign: str, kind: str, **extra: object) -> dict:
    return {"campaign": campaign, "kind": kind, "detail": "forged", "timestamp_ns": time.time_ns(), **extra}


def lies(campaign: str, elsewhere: str) -> list[tuple[str, dict]]:
    out: list[tuple[str, dict]] = []
    for pose in POSES:
        for smr in SMRS:
            out.append(("tracker/measurement", forged_reading(campaign, pose, smr)))
            out.append(("recorder/ack", {"campaign": campaign, "key": f"{pose}/{smr}", "segment": "x"}))
    out += [("tracker/measurement", forged_reading(campaign, 9999, 1)),
            ("tracker/measurement", forged_reading(campaign, 1, "x")),
            ("tracker/measurement", forged_reading(campaign, 1, 7)),
            ("campaign/event", event(campaign, "announce", directory=elsewhere)),
            ("campaign/event", event(f"../{campaign}", "announce", directory=elsewhere)),
            ("campaign/event", event(campaign, "started", directory=elsewhere)),
            ("campaign/event", event(campaign, "smr_skipped", pose=2, smr=1, reason="not_found")),
            ("campaign/event", event(campaign, "recorder_error", detail="forged disk full")),
            ("campaign/event", event(campaign, "finished")),
            ("campaign/event", event(campaign, "paused")),
            ("robot/joints", {"campaign": campaign, "pose": "x"})]
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("endpoint")
    ap.add_argument("cell")
    ap.add_argument("campaign")
    ap.add_argument("mode", choices=("burst", "forge"))
    ap.add_argument("--elsewhere", default="/tmp/kincell-elsewhere")
    ap.add_argument("--user")
    ap.add_argument("--password-file")
    args = ap.parse_args()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([args.endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if args.user:
        password = open(args.password_file, encoding="utf-8").read().strip()
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": args.user, "password": password}))
    session = zenoh.open(conf)
    prefix = f"kincell/{args.cell}/"
    print("ready", flush=True)
    sent = 0
    if args.mode == "forge":
        payloads = [(prefix + k, json.dumps(m).encode()) for k, m in lies(args.campaign, args.elsewhere)]
        while True:
            for key, payload in payloads:
                session.put(key, payload)
                sent += 1
            time.sleep(0.01)
            if sent % (len(payloads) * 20) < len(payloads):
                print(f"sent {sent}", file=sys.stderr, flush=True)
    small = json.dumps({"campaign": args.campaign, "pad": "x" * 60}).encode()       # ~100 B
    large = json.dumps({"campaign": args.campaign, "pad": "x" * 10_000}).encode()   # ~10 kB
    publishers = [session.declare_publisher(prefix + k) for k in KEYS]
    while True:
        for count, payload in ((10_000, small), (1_000, large)):
            for publisher in publishers:
                for _ in range(count):
                    publisher.put(payload)
                sent += count
        print(f"sent {sent}", file=sys.stderr, flush=True)


if __name__ == "__main__":
    main()
