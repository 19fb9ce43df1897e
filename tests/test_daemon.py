"""``cell daemon`` and ``cell ctl`` as separate processes over real Zenoh on loopback.

The daemon is commanded only through ``cell ctl``; an exposed daemon (a router with usrpwd
authentication and an ACL) must refuse unauthenticated, wrong-password and observer clients.
"""
from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Iterator

import pytest
import yaml

from cell.record.segments import list_segments, read_segment

REPO = Path(__file__).resolve().parents[1]
QUICK = REPO / "plans" / "irb2600-quick.yaml"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_yaml(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


def ctl(config: Path, *args: str, timeout: float = 20.0) -> tuple[int, dict | None, str]:
    proc = subprocess.run([sys.executable, "-m", "cell.cli", "ctl", *args, "--config", str(config),
                           "--timeout", "3"], cwd=REPO, capture_output=True, text=True, timeout=timeout)
    reply = json.loads(proc.stdout) if proc.returncode == 0 and proc.stdout.strip() else None
    return proc.returncode, reply, proc.stderr


def wait_for(predicate, timeout: float, step: float = 0.1) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(step)
    return False


class DaemonProcess:
    def __init__(self, config: Path, log: Path) -> None:
        self.log = log
        self.proc = subprocess.Popen([sys.executable, "-m", "cell.cli", "daemon", "--config", str(config)],
                                     cwd=REPO, stdout=open(log, "w"), stderr=subprocess.STDOUT)

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                return self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                return self.proc.wait()
        return self.proc.returncode


@pytest.fixture
def local_daemon(tmp_path: Path) -> Iterator[tuple[DaemonProcess, Path]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = write_yaml(tmp_path / "cell.yaml", {"cell": "dtest", "time_scale": 0.004,
                                                 "bus": {"listen": [endpoint]}})
    daemon = DaemonProcess(config, tmp_path / "daemon.log")
    try:
        assert wait_for(lambda: ctl(config, "status")[0] == 0, 20), daemon.log.read_text()
        yield daemon, config
    finally:
        daemon.stop()


def test_daemon_runs_pauses_resumes_and_finishes(local_daemon, tmp_path: Path) -> None:
    daemon, config = local_daemon
    campaign = tmp_path / "campaign"
    # ~15 s of campaign at this time scale: room to pause it mid-way
    code, reply, err = ctl(config, "start", str(QUICK), "--campaign", str(campaign), "--time-scale", "0.03")
    assert code == 0, err
    assert reply["state"] == "running" and Path(reply["campaign"]) == campaign.resolve()
    code, reply, _ = ctl(config, "start", str(QUICK))                  # one campaign at a time
    assert code == 1
    assert wait_for(lambda: (ctl(config, "status")[1] or {}).get("progress") is not None, 20)
    code, reply, _ = ctl(config, "pause")
    assert code == 0 and reply["state"] == "pausing"
    assert wait_for(lambda: ctl(config, "status")[1]["state"] == "paused", 20)
    done_at_pause = ctl(config, "status")[1]["progress"]["done"]
    assert 0 < done_at_pause < 30
    assert all(read_segment(p).complete for p in list_segments(campaign / "log"))   # closed cleanly
    code, reply, _ = ctl(config, "resume", "--time-scale", "0")
    assert code == 0 and reply["state"] == "running"
    assert wait_for(lambda: ctl(config, "status")[1]["state"] == "finished", 60)
    status = ctl(config, "status")[1]
    assert Path(status["calibration"]).is_file()
    rows = (campaign / "measurements.csv").read_text().splitlines()[1:]
    keys = [tuple(r.split(",")[:2]) for r in rows]
    assert len(keys) == len(set(keys)) == 90                           # 30 poses x 3 SMRs, once each
    assert len(list_segments(campaign / "log")) == 2


def test_sigterm_finishes_the_reading_in_hand_and_exits_0(local_daemon, tmp_path: Path) -> None:
    daemon, config = local_daemon
    campaign = tmp_path / "campaign"
    assert ctl(config, "start", str(QUICK), "--campaign", str(campaign), "--time-scale", "0.03")[0] == 0
    assert wait_for(lambda: ((ctl(config, "status")[1] or {}).get("progress") or {}).get("done", 0) >= 2, 20)
    assert daemon.stop() == 0, daemon.log.read_text()[-3000:]
    segments = list_segments(campaign / "log")
    assert segments and all(read_segment(p).complete for p in segments)
    state = yaml.safe_load((campaign / "campaign.yaml").read_text())["state"]
    assert state == "stopped"
    # the stopped campaign continues from its record
    proc = subprocess.run([sys.executable, "-m", "cell.cli", "resume", str(campaign), "--no-solve"],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    keys = [tuple(r.split(",")[:2]) for r in (campaign / "measurements.csv").read_text().splitlines()[1:]]
    assert len(keys) == len(set(keys)) == 90


def test_liveliness_token_follows_the_process(local_daemon) -> None:
    from cell.record.bus import Bus, BusConfig
    daemon, config = local_daemon
    endpoint = yaml.safe_load(config.read_text())["bus"]["listen"][0]
    with Bus("dtest", BusConfig(mode="client", connect=(endpoint,))) as bus:
        assert bus.is_alive("alive", timeout_s=2.0)
        daemon.proc.kill()
        daemon.proc.wait()
        assert wait_for(lambda: not bus.is_alive("alive", timeout_s=0.5), 5)


# ---------------------------------------------------------------------------------- exposed

PASSWORDS = {"op": "op-secret", "obs": "obs-secret"}


@pytest.fixture
def exposed(tmp_path: Path) -> Iterator[tuple[Path, dict[str, Path]]]:
    """A daemon that is the router, with usrpwd authentication and an ACL, on loopback."""
    (tmp_path / "users").write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
    for user, password in PASSWORDS.items():
        (tmp_path / f"{user}.pw").write_text(password + "\n")
    (tmp_path / "wrong.pw").write_text("guess\n")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = write_yaml(tmp_path / "daemon.yaml", {
        "cell": "secure", "time_scale": 0.0,
        "bus": {"mode": "router", "listen": [endpoint], "users_file": str(tmp_path / "users"),
                "acl": {"operators": ["op"], "observers": ["obs"]}}})
    clients = {}
    for name, user, pw in (("operator", "op", "op.pw"), ("observer", "obs", "obs.pw"),
                           ("wrong", "op", "wrong.pw")):
        clients[name] = write_yaml(tmp_path / f"{name}.yaml", {"cell": "secure", "bus": {
            "mode": "client", "connect": [endpoint], "user": user, "password_file": str(tmp_path / pw)}})
    clients["anonymous"] = write_yaml(tmp_path / "anonymous.yaml",
                                      {"cell": "secure", "bus": {"mode": "client", "connect": [endpoint]}})
    daemon = DaemonProcess(config, tmp_path / "daemon.log")
    try:
        assert wait_for(lambda: ctl(clients["operator"], "status")[0] == 0, 20), (tmp_path / "daemon.log").read_text()
        yield tmp_path, clients
    finally:
        daemon.stop()


def test_exposed_daemon_refuses_wrong_and_missing_credentials(exposed) -> None:
    tmp, clients = exposed
    for who in ("wrong", "anonymous"):
        campaign = tmp / f"campaign-{who}"
        code, reply, err = ctl(clients[who], "start", str(QUICK), "--campaign", str(campaign))
        assert code != 0 and reply is None, (who, err)
        assert not campaign.exists()
    assert ctl(clients["operator"], "status")[1]["state"] == "idle"


def test_observer_reads_but_cannot_start(exposed) -> None:
    tmp, clients = exposed
    campaign = tmp / "campaign-observer"
    code, reply, err = ctl(clients["observer"], "start", str(QUICK), "--campaign", str(campaign))
    assert code != 0 and not campaign.exists()
    assert ctl(clients["observer"], "status")[0] != 0        # cmd/* is the operators' alone
    code, reply, err = ctl(clients["operator"], "start", str(QUICK), "--campaign", str(tmp / "campaign-op"))
    assert code == 0, err
    assert reply["state"] == "running"
