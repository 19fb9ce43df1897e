"""SMR readings: the measurements CSV (docs/design.md) and its in-memory form.

CSV: one row per SMR reading, ``pose,smr,q1..qN,x,y,z[,from_q1..from_qN]``; smr is 1-based, joints
in degrees, x y z in mm in the tracker frame. ``from_q1..from_qN`` (degrees, optional, all or
none): the joint values the robot came from to reach the pose (its approach, which backlash
depends on), recorded. Without them the file is taken to be in measurement order: each pose
approached from the pose of the row before it, the first from itself (no backlash information);
that approach is inferred, not recorded, and ``--model auto`` fits no backlash to it. Extra
columns are allowed and ignored. In memory joints are radians and smr is 0-based, as everywhere
inside the solver.

The reader is bounded (``solver.fileio``: regular files only, size and line length limited, a
UTF-8 byte-order mark accepted) and refuses values no instrument can produce, so that nothing it
accepts can make the solver overflow or divide by zero: pose ids must fit int64, coordinates lie
within MAX_COORDINATE_MM, joints within MAX_JOINT_DEG, and two SMRs of one pose at least
MIN_SMR_SEPARATION_MM apart.
"""
from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from solver.errors import InputError
from solver.fileio import csv_records, csv_rows, parse_real
from solver.model import MAX_SMRS, RobotModel

# 1 km: laser trackers measure out to ~80 m, so a coordinate beyond this is a unit or typing error
# (1.7e308 overflows every square the solver takes).
MAX_COORDINATE_MM = 1e6
# 10,000 degrees (~28 turns): more than any arm joint turns; beyond it a reading is in other units
# (encoder counts, say). A robot's own limits are checked as well when the model is given.
MAX_JOINT_DEG = 1e4
POSE_ID_RANGE = (-2**63, 2**63 - 1)     # the pose column is held as int64
# SMRs are balls about 10 mm across or more, so two centres this close are one SMR read twice
# (or made-up data); the triangle of such a pose has no orientation.
MIN_SMR_SEPARATION_MM = 5.0


def pose_groups(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(pose, return_index=True, return_inverse=True)[1:]``: the row where each
    distinct pose id (ascending) first appears, and each row's pose in that order. Readings in
    order of their pose ids (a campaign's, a simulation's) are grouped without the sort: a fit
    groups them three times, and at 3x10^4 readings each sort took 1.8 ms, the scan 0.1."""
    pose = np.asarray(pose)
    if pose.ndim == 1 and pose.size and bool((pose[1:] >= pose[:-1]).all()):
        starts = np.empty(pose.size, dtype=bool)
        starts[0] = True
        np.not_equal(pose[1:], pose[:-1], out=starts[1:])
        return np.flatnonzero(starts), np.cumsum(starts, dtype=np.intp) - 1
    _, first, inverse = np.unique(pose, return_index=True, return_inverse=True)
    return first, inverse.reshape(-1)


@dataclass(frozen=True)
class Measurements:
    """N SMR readings. Rows of one pose share ``pose``, ``q`` and ``approach``.

    ``approach`` not given: the readings are in measurement order (``in_order_approach``); it is
    fixed at construction, so a selection keeps each pose's approach.

    ``approach_recorded``: whether the approach is a record of where the robot came from (the
    CSV's from_q columns, a campaign's readings, a simulation) rather than inferred from the row
    order. An inferred approach is a guess (a raster grid confounds it with position, a cleaned
    file's removed rows break it), so ``--model auto`` fits no backlash to it
    (``solver.selection``). None: recorded exactly when ``approach`` is given.
    """

    pose: np.ndarray   # (N,) int, pose id as in the CSV
    smr: np.ndarray    # (N,) int, 0-based SMR index
    q: np.ndarray      # (N, n) rad, joint readings
    xyz: np.ndarray    # (N, 3) mm, tracker frame
    approach: np.ndarray = None   # type: ignore[assignment]  # (N, n) rad, came from; None: in order
    approach_recorded: bool = None   # type: ignore[assignment]  # None: whether approach is given

    def __post_init__(self) -> None:
        if self.approach_recorded is None:
            object.__setattr__(self, "approach_recorded", self.approach is not None)
        else:
            object.__setattr__(self, "approach_recorded", bool(self.approach_recorded))
        if self.approach is None:
            object.__setattr__(self, "approach", in_order_approach(self.pose, self.q))
        elif np.shape(self.approach) != np.shape(self.q):
            raise ValueError(f"approach has shape {np.shape(self.approach)}, q {np.shape(self.q)}")

    def __len__(self) -> int:
        return int(self.pose.shape[0])

    @property
    def n_joints(self) -> int:
        return int(self.q.shape[1])

    def pose_ids(self) -> np.ndarray:
        """Distinct pose ids in order of first appearance."""
        return self.pose[np.sort(pose_groups(self.pose)[0])]

    def joints_by_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Joints once per distinct pose (P, n) and each reading's row in it (N,), so kinematics
        can be computed per pose rather than per reading."""
        first, inverse = pose_groups(self.pose)
        return self.q[first], inverse

    def on_grid(self, n_smrs: int) -> bool:
        """Every one of ``n_smrs`` SMRs read at every pose, pose by pose and SMR by SMR (a
        campaign's readings, a simulation's): row i is SMR i % n_smrs at the (i // n_smrs)-th
        pose, so the readings are a (poses, n_smrs, 3) grid without a gather."""
        first, pose_of_row = pose_groups(self.pose)
        n = len(self)
        return n == first.size * n_smrs and bool((pose_of_row * n_smrs + self.smr == np.arange(n)).all())

    def approach_by_pose(self) -> np.ndarray:
        """The approach once per distinct pose (P, n), rows as ``joints_by_pose``'s."""
        return self.approach[pose_groups(self.pose)[0]]

    def select(self, rows: np.ndarray) -> "Measurements":
        """The readings at boolean mask or indices ``rows``."""
        return Measurements(self.pose[rows], self.smr[rows], self.q[rows], self.xyz[rows], self.approach[rows],
                            self.approach_recorded)

    def of_poses(self, pose_ids: np.ndarray) -> "Measurements":
        return self.select(np.isin(self.pose, pose_ids))

    def of_smrs(self, smrs: list[int] | tuple[int, ...]) -> "Measurements":
        return self.select(np.isin(self.smr, list(smrs)))

    def pose_table(self, n_smrs: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per pose: ids (P,), joints (P, n) and SMR positions (P, n_smrs, 3) with NaN where missing."""
        first, inverse = pose_groups(self.pose)
        order = np.argsort(first)                   # distinct poses in order of first appearance
        ids = self.pose[first[order]]
        rank = np.empty(order.size, dtype=int)
        rank[order] = np.arange(order.size)
        rows = rank[inverse]                # each reading's row in the table
        q = np.empty((len(ids), self.n_joints))
        q[rows] = self.q
        xyz = np.full((len(ids), n_smrs, 3), np.nan)
        xyz[rows, self.smr] = self.xyz
        return ids, q, xyz

    def approach_table(self) -> np.ndarray:
        """The approach per pose (P, n), rows as ``pose_table``'s."""
        return self.approach[np.sort(pose_groups(self.pose)[0])]


def in_order_approach(pose: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The approach of readings in measurement order: each pose from the pose before it (in order
    of first appearance), the first from itself."""
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or len(pose) == 0:
        return q.copy()
    first, inverse = pose_groups(pose)
    rank = np.argsort(np.argsort(first))               # each distinct pose's place in the order
    by_rank = q[np.sort(first)]                        # joints of the k-th pose measured
    previous = by_rank[np.maximum(rank - 1, 0)]        # of the one before it (the first: itself)
    return previous[inverse]

def read_measurements(path: str | Path, model: RobotModel | None = None) -> Measurements:
    """Read and check a measurements CSV. With ``model``, joints must lie within its limits and
    SMR indices within its SMR count. Every problem raises InputError naming file and line; the
    file's form (header, line lengths, CSV syntax, row widths) is checked before any value, then
    the values at the first line that breaks a check."""
    rows = _rows_of(Path(path), model)
    # a good file by whole columns; anything wrong, row by row, which says what and where
    poses, smrs, qs, xyzs, lines, froms = _columns(rows) or _checked_rows(rows)
    _check_geometry(rows.path, poses, smrs, xyzs, lines)
    out = (poses, smrs, np.radians(qs), xyzs)
    # from_q given: the approach recorded; else the row order's, inferred (``in_order_approach``)
    return Measurements(*out) if froms is None else Measurements(*out, np.radians(froms))


@dataclass(frozen=True)
class _Rows:
    """A measurements CSV's data rows, its header checked: what both readings of the values read."""

    path: Path
    records: list[tuple[int, list[str]]]     # (line, fields) of each data row
    col: dict[str, int]                      # column index of each column read
    joint_cols: list[str]                    # q1..qN
    approach_cols: list[str]                 # from_q1..from_qN, or none
    model: RobotModel | None
    n_smrs: int


def _rows_of(path: Path, model: RobotModel | None) -> _Rows:
    rows = csv_rows(path)
    _, header = next(rows, (1, []))
    if not header:
        raise InputError(path, "empty file; expected a header pose,smr,q1..qN,x,y,z", line=1)
    header = [h.strip() for h in header]
    joint_cols: list[str] = []
    while f"q{len(joint_cols) + 1}" in header:
        joint_cols.append(f"q{len(joint_cols) + 1}")
    need = ["pose", "smr", *joint_cols, "x", "y", "z"]
    missing = [c for c in need if c not in header] or ([] if joint_cols else ["q1"])
    if missing:
        raise InputError(path, f"missing column {missing[0]!r}; the header must hold "
                               "pose,smr,q1..qN,x,y,z", line=1, field=missing[0])
    n_joints = len(joint_cols)
    if model is not None and n_joints != model.n_joints:
        raise InputError(path, f"{n_joints} joint columns but the robot has {model.n_joints} joints",
                         line=1, field=f"q{min(n_joints, model.n_joints) + 1}")
    approach_cols = [f"from_q{i + 1}" for i in range(n_joints)]
    given = [c for c in approach_cols if c in header]
    if given and len(given) < n_joints:
        absent = next(c for c in approach_cols if c not in header)
        raise InputError(path, f"missing column {absent!r}; the approach columns are all of "
                               f"from_q1..from_q{n_joints} or none", line=1, field=absent)
    if not given and any(h.startswith("from_q") for h in header):
        stray = next(h for h in header if h.startswith("from_q"))
        raise InputError(path, f"column {stray!r} without the approach columns from_q1..from_q{n_joints}",
                         line=1, field=stray)
    records = list(csv_records(path, rows, len(header)))
    if not records:
        raise InputError(path, "no readings after the header", line=2)
    return _Rows(path, records, {name: header.index(name) for name in need + given}, joint_cols, given,
                 model, 3 if model is None else model.n_smrs)


_Columns = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, "np.ndarray | None"]


def _columns(rows: _Rows) -> _Columns | None:
    """The readings as arrays when every check of ``_checked_rows`` passes, else None: the same
    parse (``int``, ``float``) and the same comparisons, column by column: a file of 30,000 rows
    reads in ~0.4 s instead of ~1.6 s. The row-by-row reading stays the one owner of the messages."""
    records, col, model = rows.records, rows.col, rows.model
    n = len(records)
    lines = np.fromiter((line for line, _ in records), dtype=np.int64, count=n)
    cells = list(zip(*(row for _, row in records)))     # the columns (every row has the header's)

    def parsed(name: str, kind: type) -> np.ndarray:
        return np.fromiter(map(kind, cells[col[name]]), dtype=np.int64 if kind is int else float, count=n)

    try:
        poses, smrs = parsed("pose", int), parsed("smr", int)
        qs = np.stack([parsed(c, float) for c in rows.joint_cols], axis=1)
        froms = np.stack([parsed(c, float) for c in rows.approach_cols], axis=1) if rows.approach_cols else None
        xyzs = np.stack([parsed(c, float) for c in "xyz"], axis=1)
    except (ValueError, OverflowError):         # not a number, or a pose id beyond int64
        return None
    joints = qs if froms is None else np.concatenate([qs, froms], axis=1)
    if not (np.isfinite(joints).all() and np.isfinite(xyzs).all() and np.abs(joints).max() <= MAX_JOINT_DEG
            and np.abs(xyzs).max() <= MAX_COORDINATE_MM and 1 <= smrs.min() and smrs.max() <= rows.n_smrs):
        return None
    if model is not None:
        lo, hi = np.degrees(model.limits[:, 0]), np.degrees(model.limits[:, 1])
        if ((qs < lo - 1e-9) | (qs > hi + 1e-9)).any():
            return None
    first, inverse = pose_groups(poses)
    if (np.unique(poses * MAX_SMRS + smrs).size < n                       # a (pose, SMR) twice
            or np.abs(qs[first][inverse] - qs).max() > 1e-9                  # a pose's joints differ
            or (froms is not None and np.abs(froms[first][inverse] - froms).max() > 1e-9)):
        return None
    return poses, smrs - 1, qs, xyzs, lines, froms


def _checked_rows(rows: _Rows) -> _Columns:
    """The readings row by row, every check with its message at the first line that fails it."""
    path, col, model, n_smrs, approach_cols = rows.path, rows.col, rows.model, rows.n_smrs, rows.approach_cols
    poses, smrs, qs, xyzs, lines, froms = [], [], [], [], [], []
    seen: dict[tuple[int, int], int] = {}
    first_q: dict[int, tuple[list[float], int]] = {}
    first_from: dict[int, tuple[list[float], int]] = {}
    for line, row in rows.records:
        pose = _integer(path, line, "pose", row[col["pose"]])
        if not POSE_ID_RANGE[0] <= pose <= POSE_ID_RANGE[1]:
            raise InputError(path, f"pose id {pose} does not fit a 64-bit integer", line=line, field="pose")
        smr = _integer(path, line, "smr", row[col["smr"]])
        if not 1 <= smr <= n_smrs:
            raise InputError(path, f"SMR {smr} does not exist; expected 1..{n_smrs}", line=line, field="smr")
        if (pose, smr) in seen:
            raise InputError(path, f"pose {pose} SMR {smr} is already on line {seen[pose, smr]}",
                             line=line, field="smr")
        seen[pose, smr] = line
        q = [parse_real(path, line, c, row[col[c]], MAX_JOINT_DEG, "deg") for c in rows.joint_cols]
        if model is not None:
            for i, value in enumerate(q):
                lo, hi = np.degrees(model.limits[i])
                if not lo - 1e-9 <= value <= hi + 1e-9:
                    raise InputError(path, f"{value:g} deg is outside joint {i + 1}'s limits "
                                           f"[{lo:g}, {hi:g}]", line=line, field=f"q{i + 1}")
        if pose in first_q and np.abs(np.subtract(first_q[pose][0], q)).max() > 1e-9:
            raise InputError(path, f"pose {pose} has other joint values than on line {first_q[pose][1]}",
                             line=line, field="q")
        first_q.setdefault(pose, (q, line))
        if approach_cols:
            came = [parse_real(path, line, c, row[col[c]], MAX_JOINT_DEG, "deg") for c in approach_cols]
            if pose in first_from and np.abs(np.subtract(first_from[pose][0], came)).max() > 1e-9:
                raise InputError(path, f"pose {pose} has another approach than on line {first_from[pose][1]}",
                                 line=line, field="from_q")
            first_from.setdefault(pose, (came, line))
            froms.append(came)
        xyz = [parse_real(path, line, c, row[col[c]], MAX_COORDINATE_MM, "mm") for c in "xyz"]
        poses.append(pose); smrs.append(smr - 1); qs.append(q); xyzs.append(xyz); lines.append(line)
    return (np.asarray(poses, dtype=np.int64), np.asarray(smrs, dtype=int), np.asarray(qs, dtype=float),
            np.asarray(xyzs, dtype=float), np.asarray(lines), np.asarray(froms, dtype=float) if approach_cols else None)


def _check_geometry(path: Path, pose: np.ndarray, smr: np.ndarray, xyz: np.ndarray, lines: np.ndarray) -> None:
    """The SMRs of each pose must be MIN_SMR_SEPARATION_MM apart, and three of them must span a
    triangle (not lie on one line), or the pose has no orientation: InputError at the first line
    where a pose breaks this."""
    where, row = pose_groups(pose)
    table = np.full((where.size, MAX_SMRS, 3), np.nan)
    table[row, smr] = xyz
    line_of = np.zeros((where.size, MAX_SMRS), dtype=int)
    line_of[row, smr] = lines
    problems = []                                   # (line, message)
    for a, b in ((0, 1), (0, 2), (1, 2)):
        gap = np.linalg.norm(table[:, a] - table[:, b], axis=1)
        for p in np.flatnonzero(gap < MIN_SMR_SEPARATION_MM):       # NaN (a missing SMR) is not below
            first, second = sorted((a, b), key=lambda k: line_of[p, k])
            problems.append((line_of[p, second], f"pose {pose[where[p]]}: SMR {second + 1} is {gap[p]:.3g} mm "
                             f"from SMR {first + 1} (line {line_of[p, first]}); two SMRs are at least "
                             f"{MIN_SMR_SEPARATION_MM:g} mm apart"))
    u, v = table[:, 1] - table[:, 0], table[:, 2] - table[:, 0]
    with np.errstate(invalid="ignore", divide="ignore"):      # missing or coincident SMRs: NaN, not flat
        sine = np.linalg.norm(np.cross(u, v), axis=1) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1))
        flat = sine < 1e-9
    for p in np.flatnonzero(flat):
        problems.append((line_of[p].max(), f"pose {pose[where[p]]}: its three SMRs lie on one line, "
                                           "so they span no orientation"))
    if problems:
        line, message = min(problems)
        raise InputError(path, message, line=int(line), field="x")


def _integer(path: Path, line: int, field: str, text: str) -> int:
    try:
        return int(text.strip())
    except ValueError:
        raise InputError(path, f"must be a whole number, got {text!r}", line=line, field=field) from None


def measurements_csv(data: Measurements, xyz: np.ndarray | None = None,
                     extra: dict[str, np.ndarray] | None = None) -> str:
    """CSV text of ``data``; ``xyz`` replaces the positions (predictions), ``extra`` adds columns.
    The approach columns ``from_q*`` are written when the approach was recorded
    (``Measurements.approach_recorded``), even where they equal the row order's, so a recorded
    approach reads back as recorded; an inferred one keeps the plain layout."""
    xyz = data.xyz if xyz is None else xyz
    extra = extra or {}
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    n = data.n_joints
    with_approach = data.approach_recorded
    writer.writerow(["pose", "smr", *[f"q{i + 1}" for i in range(n)], "x", "y", "z",
                     *([f"from_q{i + 1}" for i in range(n)] if with_approach else []), *extra])
    q_deg, from_deg = np.degrees(data.q), np.degrees(data.approach)
    for m in range(len(data)):
        writer.writerow([int(data.pose[m]), int(data.smr[m]) + 1,
                         *(repr(float(v)) for v in q_deg[m]), *(f"{v:.6f}" for v in xyz[m]),
                         *((repr(float(v)) for v in from_deg[m]) if with_approach else ()),
                         *(repr(float(col[m])) for col in extra.values())])
    return out.getvalue()


# The target/deviation layout of published tracker data sets (e.g. the UR5 set of Jacobi 2025):
# step_order, x_t y_t z_t (commanded position), x_dif y_dif z_dif (measured - commanded),
# joint_1 .. joint_N (degrees); one SMR, positions in mm.
DEVIATION_COLUMNS = ("step_order", "x_t", "y_t", "z_t", "x_dif", "y_dif", "z_dif")


def read_deviation_csv(path: str | Path) -> Measurements:
    """Readings of a target/deviation CSV (``DEVIATION_COLUMNS`` then ``joint_1..joint_N``): one
    SMR per pose, measured = target + deviation, pose ids from ``step_order``. Every problem raises
    InputError naming file, line and column, as ``read_measurements`` does."""
    path = Path(path)
    rows = csv_rows(path)
    _, header = next(rows, (1, []))
    header = [h.strip() for h in header]
    joints: list[str] = []
    while f"joint_{len(joints) + 1}" in header:
        joints.append(f"joint_{len(joints) + 1}")
    missing = [c for c in DEVIATION_COLUMNS if c not in header] or ([] if joints else ["joint_1"])
    if missing:
        raise InputError(path, f"missing column {missing[0]!r}; the header must hold "
                               f"{','.join(DEVIATION_COLUMNS)},joint_1..joint_N", line=1, field=missing[0])
    col = {name: header.index(name) for name in (*DEVIATION_COLUMNS, *joints)}
    poses, qs, xyzs = [], [], []
    seen: dict[int, int] = {}
    for line, row in csv_records(path, rows, len(header)):
        pose = _integer(path, line, "step_order", row[col["step_order"]])
        if pose in seen:
            raise InputError(path, f"step {pose} is already on line {seen[pose]}", line=line, field="step_order")
        seen[pose] = line
        value = {c: parse_real(path, line, c, row[col[c]], MAX_COORDINATE_MM, "mm") for c in DEVIATION_COLUMNS[1:]}
        poses.append(pose)
        xyzs.append([value[f"{a}_t"] + value[f"{a}_dif"] for a in "xyz"])
        qs.append([parse_real(path, line, c, row[col[c]], MAX_JOINT_DEG, "deg") for c in joints])
    if not poses:
        raise InputError(path, "no readings after the header", line=2)
    # the format has no approach: the row order's (``in_order_approach``) is inferred, not recorded
    return Measurements(np.asarray(poses, dtype=np.int64), np.zeros(len(poses), dtype=int),
                        np.radians(np.asarray(qs, dtype=float)), np.asarray(xyzs, dtype=float))
