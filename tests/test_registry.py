"""Drivers by name, like python-can's ``interface=``: built-ins, and a third party's own package
adding one through an entry point, without touching this project."""
from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from drivers.base import DriverError, DriverSpec, RobotDriver
from drivers.registry import ROBOT_GROUP, TRACKER_GROUP, DriverContext, available, open_robot
from solver.robotfile import load_robot

ROBOT = Path(__file__).resolve().parents[1] / "plans" / "robots" / "irb2600.yaml"


def test_builtins_are_listed() -> None:
    assert {"sim", "can"} <= set(available(ROBOT_GROUP))
    assert "sim" in available(TRACKER_GROUP)


def test_unknown_interface_names_the_choices() -> None:
    with pytest.raises(DriverError, match="available: .*can.*sim"):
        open_robot(DriverSpec("nonesuch"), DriverContext(load_robot(ROBOT)))


def test_a_third_party_driver_arrives_by_entry_point(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # an installed distribution as pip leaves it: a module and its dist-info with entry_points.txt
    (tmp_path / "acme_arm.py").write_text(textwrap.dedent('''
        import numpy as np
        from drivers.base import JointLimits, RobotDriver, RobotState, RobotStatus

        class AcmeArm(RobotDriver):
            interface = "acme"

            def __init__(self, context, speed=1.0):
                n = context.robot.n_joints
                self._limits = JointLimits((-90.0,) * n, (90.0,) * n, (speed,) * n, (speed,) * n)
                self._q = np.zeros(n)

            def connect(self): pass
            def close(self): pass
            @property
            def limits(self): return self._limits
            def move_to(self, target_deg, timeout_s):
                self._q = self._limits.check(target_deg)
                return self._q.copy()
            def read_joints(self): return self._q.copy()
            def stop(self): pass
            def status(self): return RobotStatus(RobotState.READY, tuple(self._q))
            def reset_fault(self): pass
    '''))
    info = tmp_path / "acme_arm-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: acme-arm\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(f"[{ROBOT_GROUP}]\nacme = acme_arm:AcmeArm\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert available(ROBOT_GROUP)["acme"] == "acme_arm:AcmeArm"
    robot = open_robot(DriverSpec("acme", {"speed": 2.0}), DriverContext(load_robot(ROBOT)))
    assert isinstance(robot, RobotDriver) and robot.limits.speed_deg_s[0] == 2.0
    assert np.allclose(robot.move_to([1, 2, 3, 4, 5, 6], 1.0), [1, 2, 3, 4, 5, 6])
    sys.modules.pop("acme_arm", None)
