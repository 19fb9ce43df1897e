"""Bad plan files are refused before anything happens: ``cell run PLAN --campaign DIR`` run for
real (``cell.cli.main`` in-process) must exit 2 with one ``error: file:line: field: message``
line, and must create neither DIR nor anything beside it. Good variants of the same plan load.

Every bad file is the test plan below with one thing wrong, so the only difference between a
file that runs (``test_the_test_plan_runs``) and one that is refused is that one thing.
"""
from __future__ import annotations

import math
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from cell.cli import main
from cell.plan import load_plan, radians_suspect
from solver.kinematics import smr_view_angles

REPO = Path(__file__).resolve().parents[1]
ROBOT = REPO / "plans" / "robots" / "irb2600.yaml"

CONFIGS = [   # the first six of plans/irb2600-quick.yaml: in limits, every SMR in view
    [3.848, 3.15, 37.515, 31.888, -23.358, -83.077],
    [47.652, -15.602, -11.606, 115.538, -70.196, -98.469],
    [49.722, -17.221, -13.058, 123.464, -95.605, -143.903],
    [27.087, 13.815, -18.356, 110.503, -62.678, -16.491],
    [0.615, 4.087, 0.429, 143.908, -11.538, 53.741],
    [-1.422, 19.004, -9.055, 157.004, 2.126, 43.158],
]


def _joints(q: list[float]) -> str:
    return "[" + ", ".join(f"{v:g}" for v in q) + "]"


def _configurations(configs: list[list[float]]) -> str:
    return "".join(f"- id: {i + 1}\n  joints: {_joints(q)}\n" for i, q in enumerate(configs))


HEAD = """\
# a plan for the tests: six configurations of plans/irb2600-quick.yaml
format: kincell.plan/1
name: test plan
robot: robots/irb2600.yaml
base_guess:
  matrix:
  - [-1.0, 0.0, 0.0, 3000.0]
  - [0.0, -1.0, 0.0, 0.0]
  - [0.0, 0.0, 1.0, -700.0]
  - [0.0, 0.0, 0.0, 1.0]
smrs:
  normals:
  - [0.0, 0.0, 1.0]   # SMR 1
  - [0.0, 0.0, 1.0]   # SMR 2
  - [0.0, 0.0, 1.0]   # SMR 3
  acceptance_deg: 30.0
search: {radius_mm: 10.0, max_radius_mm: 50.0}
dwell_s: 10.0
retries: {attempts: 4, widen: 2.0}
configurations:
"""
GOOD = HEAD + _configurations(CONFIGS) + "holdout: [2, 5]\n"


def edit(old: str, new: str, text: str = GOOD) -> str:
    assert text.count(old) == 1, old
    return text.replace(old, new)


def line_of(text: str, fragment: str) -> int:
    """1-based line of the only line of ``text`` containing ``fragment``."""
    hits = [i + 1 for i, row in enumerate(text.splitlines()) if fragment in row]
    assert len(hits) == 1, (fragment, hits)
    return hits[0]


@dataclass
class Bad:
    text: str | bytes            # the plan file
    field: str                   # the field the error names
    line: str | int              # the line it names: a fragment of that line, or its number
    says: str = ""               # a fragment the message must hold
    robot: str | None = None     # a robot file to use instead of the good one; the error is then its own


def _radians_plan() -> str:
    return HEAD + _configurations([[round(math.radians(v), 4) for v in q] for q in CONFIGS]) + "holdout: [2, 5]\n"


def _without_lines(text: str, first: str, n: int) -> str:
    rows = text.splitlines(keepends=True)
    at = line_of(text, first) - 1
    return "".join(rows[:at] + rows[at + n:])


BAD_ROBOT = ROBOT.read_text(encoding="utf-8").replace("convention: dh", "convention: craig")
SWAPPED_LIMITS = ROBOT.read_text(encoding="utf-8").replace("limits: [-180, 75]", "limits: [75, -180]")
LATIN1 = edit("name: test plan", "name: Zelle für Tests").encode("latin-1")
DUPLICATE = edit("retries: {attempts: 4, widen: 2.0}\n", "retries: {attempts: 4, widen: 2.0}\ndwell_s: 5.0\n")

ALIAS_BOMB = GOOD + "planner:\n  a0: &a0 [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]\n" + "".join(
    f"  a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]\n" for i in range(1, 7))

BAD: dict[str, Bad] = {
    # the file as a whole
    "yaml syntax: unclosed flow mapping": Bad(
        edit("max_radius_mm: 50.0}", "max_radius_mm: 50.0"), "search", "dwell_s: 10.0", "not valid YAML"),
    "yaml syntax: bad indentation": Bad(
        edit("dwell_s: 10.0", "  dwell_s: 10.0"), "dwell_s", "dwell_s", "not valid YAML"),
    "binary file": Bad(b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\x00\x00\x01\x00", "document", 1, "binary"),
    "not UTF-8 (latin-1 text)": Bad(LATIN1, "document", 3, "not UTF-8"),
    "empty file": Bad("", "document", 1, "empty"),
    "only comments": Bad("# to be planned\n# (nothing yet)\n", "document", 1, "empty"),
    "not a mapping": Bad("- format: kincell.plan/1\n- robot: robots/irb2600.yaml\n", "document", 1, "mapping"),
    "a robot model file given as the plan": Bad(
        ROBOT.read_text(encoding="utf-8"), "format", "name: ABB IRB 2600", "robot model file"),
    "unknown format": Bad(edit("format: kincell.plan/1", "format: kincell.plan/2"), "format", "format:",
                          "kincell.plan/1"),
    "missing required key": Bad(_without_lines(GOOD, "base_guess:", 6), "base_guess", "format:", "missing"),
    "unknown key (typo)": Bad(edit("dwell_s: 10.0", "dwel_s: 10.0"), "dwel_s", "dwel_s", "did you mean dwell_s"),
    "unknown nested key": Bad(edit("widen: 2.0}", "widen: 2.0, backoff_s: 1}"), "retries.backoff_s", "retries:",
                              "unknown key"),
    "duplicate key": Bad(DUPLICATE, "dwell_s", line_of(DUPLICATE, "dwell_s: 5.0"), "duplicate key"),
    "a key that is not a name": Bad(edit("dwell_s: 10.0", "dwell_s: 10.0\n5: 10.0"), "document", "5: 10.0",
                                    "keys must be names"),
    "unsafe YAML tag": Bad(edit("dwell_s: 10.0", "dwell_s: !!python/object/apply:time.sleep [5]"), "dwell_s",
                           "dwell_s", "unsupported YAML tag"),
    "alias that contains itself": Bad(edit("holdout: [2, 5]", "holdout: &h [2, *h]"), "holdout.2", "holdout:",
                                      "contains itself"),
    "alias bomb": Bad(ALIAS_BOMB, "planner", "planner:", "aliases are expanded"),
    # types and values
    "quoted number (strict)": Bad(edit("radius_mm: 10.0", 'radius_mm: "10"'), "search.radius_mm", "search:", "quoted"),
    "bool for an integer (strict)": Bad(edit("attempts: 4", "attempts: true"), "retries.attempts", "retries:",
                                        "whole number"),
    "NaN joint value": Bad(edit("[49.722, -17.221,", "[49.722, .nan,"), "configurations.3.joints.2", "49.722",
                           "finite"),
    "infinite dwell": Bad(edit("dwell_s: 10.0", "dwell_s: .inf"), "dwell_s", "dwell_s", "finite"),
    "zero search radius": Bad(edit("radius_mm: 10.0", "radius_mm: 0"), "search.radius_mm", "search:", "greater than 0"),
    "negative max search radius": Bad(edit("max_radius_mm: 50.0", "max_radius_mm: -50"), "search.max_radius_mm",
                                      "search:", "greater than 0"),
    "no attempts": Bad(edit("attempts: 4", "attempts: 0"), "retries.attempts", "retries:",
                       "greater than or equal to 1"),
    "widen below 1": Bad(edit("widen: 2.0", "widen: 0.5"), "retries.widen", "retries:", "greater than or equal to 1"),
    "acceptance over 90 deg": Bad(edit("acceptance_deg: 30.0", "acceptance_deg: 120"), "smrs.acceptance_deg",
                                  "acceptance_deg", "less than or equal to 90"),
    "acceptance zero": Bad(edit("acceptance_deg: 30.0", "acceptance_deg: 0"), "smrs.acceptance_deg",
                           "acceptance_deg", "greater than 0"),
    "planner report not a mapping": Bad(GOOD + "planner: [1, 2]\n", "planner", "planner:", "mapping"),
    "negative estimated motion": Bad(GOOD + "estimated_motion_s: -1\n", "estimated_motion_s", "estimated_motion_s",
                                     "greater than or equal to 0"),
    # configurations and holdout
    "empty configurations": Bad(HEAD.replace("configurations:\n", "configurations: []\n") + "holdout: []\n",
                                "configurations", "configurations:", "at least one configuration"),
    "configuration not a mapping": Bad(edit(f"- id: 2\n  joints: {_joints(CONFIGS[1])}",
                                            f"- {_joints(CONFIGS[1])}"), "configurations.2", "- [47.652", "mapping"),
    "configuration id not a whole number": Bad(edit("- id: 3\n", "- id: 3.5\n"), "configurations.3.id", "- id: 3.5",
                                               "whole number"),
    "duplicate configuration ids": Bad(edit("- id: 4\n", "- id: 2\n"), "configurations.4.id", line_of(GOOD, "- id: 4"),
                                       "duplicate configuration id 2"),
    "wrong number of joints": Bad(edit(", 53.741]", "]"), "configurations.5.joints", "[0.615", "5 joint values"),
    "joint outside its limits": Bad(edit("37.515", "80"), "configurations.1.joints.3", "[3.848", "limits [-180, 75]"),
    "joints in radians": Bad(_radians_plan(), "configurations.1.joints.1", "[0.0672", "looks like radians"),
    "holdout id unknown": Bad(edit("holdout: [2, 5]", "holdout: [2, 9]"), "holdout.2", "holdout:", "not a configuration"),
    "holdout id twice": Bad(edit("holdout: [2, 5]", "holdout: [2, 2]"), "holdout.2", "holdout:", "twice"),
    "holdout of every configuration": Bad(edit("holdout: [2, 5]", "holdout: [1, 2, 3, 4, 5, 6]"), "holdout",
                                          "holdout:", "none would be left"),
    # the layout guess
    "base_guess with 3 rows": Bad(edit("  - [0.0, 0.0, 0.0, 1.0]\n", ""), "base_guess.matrix", "matrix:", "4 rows"),
    "base_guess row of 3": Bad(edit("[0.0, -1.0, 0.0, 0.0]", "[0.0, -1.0, 0.0]"), "base_guess.matrix.2", "[0.0, -1.0",
                               "4 numbers"),
    "base_guess scaled (not rigid)": Bad(edit("[-1.0, 0.0, 0.0, 3000.0]", "[-2.0, 0.0, 0.0, 3000.0]"),
                                         "base_guess.matrix", "matrix:", "not a rigid transform"),
    "base_guess a reflection": Bad(edit("[0.0, 0.0, 1.0, -700.0]", "[0.0, 0.0, -1.0, -700.0]"), "base_guess.matrix",
                                   "matrix:", "reflection"),
    "base_guess last row": Bad(edit("[0.0, 0.0, 0.0, 1.0]", "[0.0, 0.0, 0.0, 2.0]"), "base_guess.matrix.4",
                               "[0.0, 0.0, 0.0, 2.0]", "[0, 0, 0, 1]"),
    "base_guess translation in metres": Bad(edit("3000.0]", "3.0]", edit("-700.0]", "-0.7]")), "base_guess.matrix",
                                            "matrix:", "looks like metres"),
    # SMRs, search, dwell
    "normals: wrong count": Bad(edit("  - [0.0, 0.0, 1.0]   # SMR 3\n", ""), "smrs.normals", "normals:",
                                "2 normals for the 3 SMRs"),
    "normals: zero length": Bad(edit("[0.0, 0.0, 1.0]   # SMR 2", "[0, 0, 0]   # SMR 2"), "smrs.normals.2", "SMR 2",
                                "zero length"),
    "normals: 2 components": Bad(edit("[0.0, 0.0, 1.0]   # SMR 1", "[0.0, 1.0]   # SMR 1"), "smrs.normals.1",
                                 "SMR 1", "[x, y, z]"),
    "acceptance in radians": Bad(edit("acceptance_deg: 30.0", "acceptance_deg: 0.52"), "smrs.acceptance_deg",
                                 "acceptance_deg", "looks like radians"),
    "search radius in metres": Bad(edit("{radius_mm: 10.0, max_radius_mm: 50.0}",
                                        "{radius_mm: 0.01, max_radius_mm: 0.05}"), "search.radius_mm", "search:",
                                   "looks like metres"),
    "max search radius below the first": Bad(edit("max_radius_mm: 50.0", "max_radius_mm: 5.0"),
                                             "search.max_radius_mm", "search:", "below the first search radius"),
    "dwell in milliseconds": Bad(edit("dwell_s: 10.0", "dwell_s: 5000"), "dwell_s", "dwell_s", "milliseconds"),
    # visibility under the layout guess
    "an SMR out of view at one configuration": Bad(edit("-62.678", "-75"), "configurations.4.joints", "[27.087",
                                                   "configuration 4: SMR 2 faces 32.1 deg"),
    "SMR normals pointing into the flange": Bad(GOOD.replace("[0.0, 0.0, 1.0]", "[0.0, 0.0, -1.0]"),
                                                "configurations.1.joints", "[3.848", "6 of 6 configurations"),
    # the robot model
    "robot file missing": Bad(edit("robot: robots/irb2600.yaml", "robot: robots/irb4600.yaml"), "robot", "robot:",
                              "does not exist"),
    "robot file invalid": Bad(GOOD, "convention", "convention:", "unknown convention", robot=BAD_ROBOT),
    "robot file with swapped limits": Bad(GOOD, "joints.3.limits", "[75, -180]", "must be below", robot=SWAPPED_LIMITS),
}


# ------------------------------------------------------------------------------------ helpers

def write_plan(folder: Path, text: str | bytes, robot: str | None = None) -> Path:
    (folder / "robots").mkdir(parents=True, exist_ok=True)
    if robot is None:
        shutil.copyfile(ROBOT, folder / "robots" / "irb2600.yaml")
    else:
        (folder / "robots" / "irb2600.yaml").write_text(robot, encoding="utf-8")
    plan = folder / "plan.yaml"
    if isinstance(text, bytes):
        plan.write_bytes(text)
    else:
        plan.write_text(text, encoding="utf-8")
    return plan


def snapshot(root: Path) -> dict[Path, bytes | None]:
    return {p: (p.read_bytes() if p.is_file() else None) for p in sorted(root.rglob("*"))}


def expect_refused(capsys: pytest.CaptureFixture[str], argv: list[object], head: str, root: Path) -> str:
    """``cell argv``: exit 2, one ``error: <head>`` line, nothing created or changed under ``root``.
    ``head`` is ``file:line: field: ``; the error also names the column, ``file:line:column:``
    (which column is tests/test_files.py's business)."""
    before = snapshot(root)
    capsys.readouterr()
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    assert code == 2, err
    errors = [row for row in err.splitlines() if row.startswith("error: ")]
    assert len(errors) == 1, err
    place, rest = head.split(": ", 1)
    assert re.match(re.escape("error: " + place) + r":\d+: " + re.escape(rest), errors[0]), \
        f"\n{errors[0]}\nexpected the head: {place}:<column>: {rest}"
    assert snapshot(root) == before, "a refused plan must not create anything"
    return errors[0][len("error: "):]


# -------------------------------------------------------------------------------------- tests

def test_there_are_enough_kinds_of_bad_plan() -> None:
    assert len({(b.field, b.says) for b in BAD.values()}) >= 15     # distinct errors, not restatements


@pytest.mark.parametrize("kind", list(BAD))
def test_bad_plan_is_refused_before_a_campaign_exists(kind: str, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    bad = BAD[kind]
    plan = write_plan(tmp_path, bad.text, bad.robot)
    campaign = tmp_path / "out" / "deeper" / "campaign"       # no part of it exists yet
    if bad.robot is not None:
        path, text = (tmp_path / "robots" / "irb2600.yaml").resolve(), bad.robot
    else:
        path, text = plan, bad.text
    if isinstance(bad.line, int):
        line = bad.line
    else:
        assert isinstance(text, str)
        line = line_of(text, bad.line)
    message = expect_refused(capsys, ["run", plan, "--campaign", campaign], f"{path}:{line}: {bad.field}: ", tmp_path)
    assert bad.says in message, message
    assert not (tmp_path / "out").exists()


def test_bad_plan_without_campaign_option_creates_no_campaigns_folder(tmp_path: Path, monkeypatch,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """Without --campaign the directory would be ./campaigns/<plan>-<time>: not even that appears."""
    plan = write_plan(tmp_path, edit("dwell_s: 10.0", "dwell_s: 5000"))
    monkeypatch.chdir(tmp_path)
    expect_refused(capsys, ["run", plan], f"{plan}:{line_of(GOOD, 'dwell_s')}: dwell_s: ", tmp_path)
    assert not (tmp_path / "campaigns").exists()


def test_the_plan_is_judged_before_the_campaign_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--campaign`` naming a directory that already holds a campaign: a bad plan is reported as
    such (the plan is loaded first), and the existing campaign is left exactly as it was."""
    plan = write_plan(tmp_path, edit("holdout: [2, 5]", "holdout: [2, 9]"))
    campaign = tmp_path / "old"
    (campaign / "log").mkdir(parents=True)
    (campaign / "plan.yaml").write_text("# an earlier campaign\n", encoding="utf-8")
    message = expect_refused(capsys, ["run", plan, "--campaign", campaign],
                             f"{plan}:{line_of(GOOD, 'holdout:')}: holdout.2: ", tmp_path)
    assert "holdout id 9" in message


def test_the_test_plan_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The plan every bad file is made from runs through the same command, and the campaign
    directory (and its missing parents) appears; the frozen copy loads to the same plan."""
    plan = write_plan(tmp_path, GOOD)
    campaign = tmp_path / "out" / "deeper" / "campaign"
    assert main(["run", str(plan), "--campaign", str(campaign), "--no-solve"]) == 0, capsys.readouterr().err
    assert (campaign / "measurements.csv").is_file()
    assert load_plan(campaign / "plan.yaml").fingerprint() == load_plan(plan).fingerprint()


# ------------------------------------------------------------------------------- good variants

def _rz(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _four_decimal_base() -> str:
    """The same tracker position (3000, 0, 700) in the base frame with its frame turned 45 deg
    about z, written by hand to 4 decimals (0.7071): still rigid to the plan's tolerance."""
    R = np.round(_rz(45.0) @ np.diag([-1.0, -1.0, 1.0]), 4)
    t = np.round(-R @ np.array([3000.0, 0.0, 700.0]), 1)
    rows = [list(R[i]) + [t[i]] for i in range(3)] + [[0.0, 0.0, 0.0, 1.0]]
    return "base_guess:\n  matrix:\n" + "".join(f"  - {_joints(r)}\n" for r in rows)


FLOW = ("{format: kincell.plan/1, name: test plan, robot: robots/irb2600.yaml,\n"
        " base_guess: {matrix: [[-1, 0, 0, 3000], [0, -1, 0, 0], [0, 0, 1, -700], [0, 0, 0, 1]]},\n"
        " smrs: {normals: [[0, 0, 1], [0, 0, 1], [0, 0, 1]], acceptance_deg: 30},\n"
        " search: {radius_mm: 10, max_radius_mm: 50}, dwell_s: 10, retries: {attempts: 4, widen: 2},\n"
        " configurations: [" + ", ".join(f"{{id: {i + 1}, joints: {_joints(q)}}}" for i, q in enumerate(CONFIGS))
        + "],\n holdout: [2, 5]}\n")

GOOD_VARIANTS: dict[str, str] = {
    "as written": GOOD,
    "comments everywhere": "\n".join(f"{row}  # note {i}" if row and not row.startswith("#") else row
                                     for i, row in enumerate(GOOD.splitlines())) + "\n# the end\n",
    "flow style, whole numbers for floats": FLOW,
    "byte order mark": "\ufeff" + GOOD,
}
SAME_PLAN_VARIANTS = set(GOOD_VARIANTS)          # the same values: the same fingerprint
GOOD_VARIANTS |= {
    "holdout empty": edit("holdout: [2, 5]", "holdout: []"),
    "holdout left out, normals and policies defaulted": HEAD.split("smrs:")[0] + "configurations:\n"
                                                        + _configurations(CONFIGS),
    "planner report and motion estimate": GOOD + "estimated_motion_s: 12.5\nplanner:\n  seed: 3\n"
                                          "  coverage: {joint_range_used: [0.4, 0.3]}\n  notes: [greedy tour]\n",
    "hand-written rotation to 4 decimals": GOOD.replace(HEAD[HEAD.index("base_guess:"):HEAD.index("smrs:")],
                                                        _four_decimal_base()),
    "small whole-degree moves near home are not taken for radians":
        HEAD + _configurations([[0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 5, 0], [2, 0, 0, 3, 4, 0], [-3, 1, 0, 0, 2, 1]]),
    "a dwell of several minutes": edit("dwell_s: 10.0", "dwell_s: 300"),
}


@pytest.mark.parametrize("variant", list(GOOD_VARIANTS))
def test_good_variants_load(variant: str, tmp_path: Path) -> None:
    plan = load_plan(write_plan(tmp_path, GOOD_VARIANTS[variant]))
    assert plan.joints_deg().shape[1] == 6 and plan.ids == list(range(1, len(plan.ids) + 1))
    if variant in SAME_PLAN_VARIANTS:
        reference = load_plan(write_plan(tmp_path / "reference", GOOD))
        assert plan.fingerprint() == reference.fingerprint()
        assert plan.spec.holdout == (2, 5) and np.array_equal(plan.joints_deg(), np.array(CONFIGS))


def test_planner_report_does_not_change_the_fingerprint(tmp_path: Path) -> None:
    plain = load_plan(write_plan(tmp_path / "a", GOOD))
    reported = load_plan(write_plan(tmp_path / "b", GOOD + "planner: {seed: 3, condition_number: 41.2}\n"))
    assert reported.spec.planner == {"seed": 3, "condition_number": 41.2}
    assert reported.fingerprint() == plain.fingerprint()


def test_visibility_tolerance_covers_file_rounding(tmp_path: Path) -> None:
    """An acceptance angle a hair (0.005 deg) below the widest view angle of the plan still loads
    (joints are written to 0.001 deg); 0.05 deg below is refused."""
    plan = load_plan(write_plan(tmp_path, GOOD))
    widest = float(np.degrees(smr_view_angles(plan.robot.with_base(plan.base_guess),
                                              np.radians(plan.joints_deg()), plan.smr_normals())).max())
    load_plan(write_plan(tmp_path / "edge", edit("acceptance_deg: 30.0", f"acceptance_deg: {widest - 0.005:.6f}")))
    with pytest.raises(Exception, match="beyond its acceptance"):
        load_plan(write_plan(tmp_path / "over", edit("acceptance_deg: 30.0", f"acceptance_deg: {widest - 0.05:.6f}")))


@pytest.mark.parametrize("name", ["irb2600.yaml", "irb2600-quick.yaml"])
def test_the_repository_plans_load_and_are_not_taken_for_radians(name: str) -> None:
    plan = load_plan(REPO / "plans" / name)
    lower, upper = np.degrees(plan.robot.limits).T
    assert radians_suspect(plan.joints_deg(), lower, upper) is None
    # the same plan converted to radians is caught, at its first value
    assert radians_suspect(np.radians(plan.joints_deg()).round(4), lower, upper) == (0, 0)
