"""Drivers by name, like python-can's ``interface=``: built-ins, and a third party's own package
adding one through an entry point, without touching this project."""
from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from cell.cli import main
from cell.config import load_config
from drivers.base import DriverError, DriverOptions, DriverSpec, RobotDriver
from drivers.registry import (ROBOT_GROUP, TRACKER_GROUP, DriverContext, available, driver_class, open_robot,
                              options_model)
from solver.robotfile import load_robot

REPO = Path(__file__).resolve().parents[1]
ROBOT = REPO / "plans" / "robots" / "irb2600.yaml"


def test_builtins_are_listed() -> None:
    assert {"sim", "can"} <= set(available(ROBOT_GROUP))
    assert "sim" in available(TRACKER_GROUP)


def test_unknown_interface_names_the_choices() -> None:
    with pytest.raises(DriverError, match="available: .*can.*sim"):
        open_robot(DriverSpec("nonesuch"), DriverContext(load_robot(ROBOT)))


@pytest.fixture()
def acme(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """A third party's robot driver installed as pip leaves it: a module and its dist-info with
    entry_points.txt. It predates driver schemas: no ``Options``, keyword options."""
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
            def _move_to(self, target_deg, timeout_s):
                self._q = target_deg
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
    yield tmp_path
    sys.modules.pop("acme_arm", None)


def test_a_third_party_driver_arrives_by_entry_point(acme: Path) -> None:
    assert available(ROBOT_GROUP)["acme"] == "acme_arm:AcmeArm"
    robot = open_robot(DriverSpec("acme", {"speed": 2.0}), DriverContext(load_robot(ROBOT)))
    assert isinstance(robot, RobotDriver) and robot.limits.speed_deg_s[0] == 2.0
    assert np.allclose(robot.move_to([1, 2, 3, 4, 5, 6], 1.0), [1, 2, 3, 4, 5, 6])


def test_a_driver_without_a_schema_has_its_option_names_checked(acme: Path, tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    """Without ``Options`` the names are checked against the driver's constructor when the cell
    config loads (values are the driver's business); good options reach it as keywords."""
    config = tmp_path / "cell.yaml"
    config.write_text("robot:\n  interface: acme\n  sped: 2.0\n", encoding="utf-8")
    code = main(["run", str(REPO / "plans" / "irb2600-quick.yaml"), "--campaign", str(tmp_path / "c"),
                 "--config", str(config)])
    assert code == 2
    assert f"error: {config}:3:3: robot.sped: unknown option 'sped'; AcmeArm takes speed" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()
    config.write_text("robot:\n  interface: acme\n  speed: 2.5\n", encoding="utf-8")
    spec = load_config(config).robot.spec()
    assert spec == DriverSpec("acme", {"speed": 2.5})
    assert open_robot(spec, DriverContext(load_robot(ROBOT))).limits.speed_deg_s[0] == 2.5
    with pytest.raises(DriverError, match="unknown option 'sped'"):
        open_robot(DriverSpec("acme", {"sped": 2.0}), DriverContext(load_robot(ROBOT)))


def test_every_builtin_driver_declares_its_options() -> None:
    for group in (ROBOT_GROUP, TRACKER_GROUP):
        for interface in ("sim", "can") if group == ROBOT_GROUP else ("sim",):
            model = options_model(driver_class(group, interface))
            assert model is not None and issubclass(model, DriverOptions)
            model()                                    # every option has a default
