"""The campaign report: one HTML page with PNG figures, readable offline, and the exports beside it.

What a person checks after a campaign, in the order of the page: how much the calibration
improved the arm (before/after errors per SMR and per configuration — the paper's Figs. 2–4), how
it does on configurations it never saw (held-out), how the methods compare on these readings
(Table 3, Figs. 5–6), what the parameters became and how sure we are (1-sigma, identifiable or
held), and whether the campaign itself went well (duration, retries, what was skipped and why,
how far the cell's aim was off).

Everything is made from files on disk — calibration.yaml, measurements.csv, the robot model and
the campaign's record (``CampaignFacts``, gathered by ``cell.reporting``) — so the report written
at a campaign's end and ``cell report DIR`` later are the same. Figures use matplotlib's object
API (no pyplot state: the daemon reports on a worker thread), except Fig. 5, which is
``solver.compare.plot_comparison`` as ``cell compare`` draws it.
"""
from __future__ import annotations

import datetime as dt
import html
import logging
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Callable, Sequence

import numpy as np

from solver.compare import ComparisonTable, compare, plot_comparison
from solver.exports import CalibrationFile, Exports, ParameterRow, write_exports
from solver.measurements import Measurements
from solver.metrics import Metrics, PoseErrors, evaluate, pose_errors
from solver.model import RobotModel
from solver.registration import register

log = logging.getLogger(__name__)

# One look for every figure: sizes in inches at DPI give ~1150 px, the page's column width.
DPI = 110
WIDE = 10.4
STYLE = MappingProxyType({
    "font.size": 9.5, "axes.titlesize": 10.5, "axes.labelsize": 9.5, "legend.fontsize": 8.5,
    "xtick.labelsize": 8.5, "ytick.labelsize": 8.5, "axes.grid": True, "grid.alpha": 0.3,
    "axes.spines.top": False, "axes.spines.right": False, "savefig.dpi": DPI,
})
POSE_AXIS = "configuration, in the plan's order (the order measured)"
BEFORE, AFTER, HELD = "#c0392b", "#1f6fb2", "#d9d9d9"
SMR_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c")
EULER = ("|Δa| (about x)", "|Δb| (about y)", "|Δc| (about z)")
FILES = (("calibration.yaml", "the calibration result (kincell.calibration/1)"),
         ("calibration.urdf", "the calibrated arm as URDF (metres; root link: the tracker)"),
         ("parameters.csv", "the parameter table below"),
         ("measurements.csv", "every SMR reading of the campaign"))


@dataclass(frozen=True)
class PredictionLog:
    """Where the cell aimed the tracker against where it found each SMR, in the order measured."""

    pose: np.ndarray           # (R,) configuration id
    smr: np.ndarray            # (R,) 1-based
    error_mm: np.ndarray       # (R,) |reading - prediction|
    first_in_pose: np.ndarray  # (R,) bool: aimed by the model (later SMRs: by the offset found)


@dataclass(frozen=True)
class CampaignFacts:
    """What the campaign's MCAP record says about how the measuring went."""

    campaign: str
    configurations: int                         # in the plan
    measured: int                               # with at least one reading
    readings: int
    retries: int
    retry_reasons: dict[str, int]               # failure kind -> count
    skipped_poses: dict[int, str]               # configuration -> reason (no SMR read)
    skipped_smrs: dict[tuple[int, int], str]    # (configuration, SMR) -> reason
    segments: list[str]
    plan_ids: list[int] = field(default_factory=list)   # configurations in plan order
    started_ns: int | None = None               # first message
    ended_ns: int | None = None                 # last durable record (reading or give-up)
    recording_s: float = 0.0                    # sum over segments (excludes time between runs)
    tracker_s: float = 0.0                      # the tracker's own time for the readings kept
    search_radius_mm: float | None = None       # the plan's first search radius
    incidents: list[tuple[int, str, str]] = field(default_factory=list)   # (time ns, kind, detail)
    prediction: PredictionLog | None = None


@dataclass(frozen=True)
class ReportFiles:
    page: Path
    figures: list[Path]
    exports: Exports


@dataclass(frozen=True)
class _Figure:
    name: str
    caption: str
    size_px: tuple[int, int]


@dataclass(frozen=True)
class _Set:
    """One model's errors on the campaign's readings, with the held-out configurations marked."""

    errors: PoseErrors
    fit_rows: np.ndarray        # (N,) bool: reading used by the fit
    fit_complete: np.ndarray    # (P3,) bool: complete pose used by the fit


def write_outputs(directory: Path, nominal: RobotModel, data: Measurements, calibration: CalibrationFile,
                  facts: CampaignFacts | None = None) -> ReportFiles:
    """The exports next to calibration.yaml and ``directory/report/`` (replaced whole, so no
    figure of an earlier report survives a regeneration)."""
    directory = Path(directory)
    held = np.intersect1d(np.asarray(calibration.holdout_poses, dtype=int), data.pose)
    fit = data.select(~np.isin(data.pose, held))
    start = register(nominal, fit)          # the solver's own start: the "before" of every figure
    exports = write_exports(directory, nominal, start, calibration)
    final = directory / "report"
    tmp = directory / f".report.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        figures = _write_page(tmp, nominal, start, data, held, calibration, exports.rows, facts)
        old = directory / f".report.old-{os.getpid()}"
        if final.exists():
            final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return ReportFiles(page=final / "index.html", figures=[final / f for f in figures], exports=exports)


# ------------------------------------------------------------------------------------ figures

def _figure(rows: int = 1, cols: int = 1, height: float = 3.6, **kw):
    from matplotlib.figure import Figure
    fig = Figure(figsize=(WIDE, height), dpi=DPI, layout="constrained")
    return fig, fig.subplots(rows, cols, squeeze=False, **kw)


def _png_size(path: Path) -> tuple[int, int]:
    """Width and height from a PNG's IHDR chunk (the page gives every image its size, so the
    layout does not jump while images load)."""
    head = path.read_bytes()[:24]
    if head[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError(f"{path} is not a PNG")
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def _save(fig, out: Path, name: str, caption: str, figures: list[_Figure]) -> None:
    fig.savefig(out / name)
    figures.append(_Figure(name, caption, _png_size(out / name)))


def _held_bands(ax, held_index: np.ndarray) -> None:
    for i in held_index:
        ax.axvspan(i + 0.5, i + 1.5, color=HELD, lw=0, zorder=0)


def _held_legend(ax, shown: bool) -> None:
    from matplotlib.patches import Patch
    handles, labels = ax.get_legend_handles_labels()
    if shown:
        handles.append(Patch(color=HELD))
        labels.append("held out")
    ax.legend(handles, labels, ncols=len(labels), loc="upper right", framealpha=0.9)


def _boxes(ax, groups: Sequence[np.ndarray], positions: Sequence[float], colours: Sequence[str],
           width: float = 0.6, log: bool = False) -> None:
    """Box chart in the paper's manner (whiskers 1.5 IQR, outliers shown) with the mean marked."""
    keep = [i for i, g in enumerate(groups) if len(g)]
    if not keep:
        return
    parts = ax.boxplot([groups[i] for i in keep], positions=[positions[i] for i in keep], widths=width,
                       patch_artist=True, showmeans=True, manage_ticks=False,
                       flierprops={"markersize": 3, "alpha": 0.6},
                       meanprops={"marker": "^", "markersize": 4, "markerfacecolor": "white",
                                  "markeredgecolor": "black"},
                       medianprops={"color": "black", "lw": 1})
    for patch, i in zip(parts["boxes"], keep):
        patch.set_facecolor(colours[i])
        patch.set_alpha(0.75)
    if log:
        ax.set_yscale("log")


def _per_pose(values: np.ndarray, index: np.ndarray, n: int) -> np.ndarray:
    """Values at pose indices as a length-n series with NaN gaps where a pose has none."""
    out = np.full(n, np.nan)
    out[index] = values
    return out


def _plot_position(out: Path, data: Measurements, n_smrs: int, before: _Set, after: _Set,
                   method: str, held_index: np.ndarray, pose_index: np.ndarray, n_poses: int,
                   figures: list[_Figure]) -> None:
    smrs = range(n_smrs)
    labels = [f"SMR {k + 1}" for k in smrs]
    has_held = bool(held_index.size)
    # Figs. 2a / 3a: box charts per SMR, before and after (fit set; held-out beside it after)
    fig, axes = _figure(1, 2, height=3.5)
    ax = axes[0, 0]
    _boxes(ax, [before.errors.position_mm[(data.smr == k) & before.fit_rows] for k in smrs],
           list(smrs), SMR_COLOURS)
    ax.set_xticks(list(smrs), labels)
    ax.set_ylabel("position error / mm")
    ax.set_title("(a) before: nominal kinematics, registered base")
    ax = axes[0, 1]
    pos_fit = [k * (2.2 if has_held else 1.0) for k in smrs]
    groups, positions, colours = [], [], []
    for k in smrs:
        groups.append(after.errors.position_mm[(data.smr == k) & after.fit_rows])
        positions.append(pos_fit[k])
        colours.append(SMR_COLOURS[k])
        if has_held:
            groups.append(after.errors.position_mm[(data.smr == k) & ~after.fit_rows])
            positions.append(pos_fit[k] + 1.0)
            colours.append("#bbbbbb")
    _boxes(ax, groups, positions, colours, width=0.7 if has_held else 0.6)
    if has_held:
        ax.set_xticks([p + 0.5 for p in pos_fit], [f"{lab}\nfit | held out" for lab in labels])
    else:
        ax.set_xticks(pos_fit, labels)
    ax.set_ylabel("position error / mm")
    ax.set_title(f"(b) after: calibrated ({method})")
    _save(fig, out, "position_box.png",
          "Absolute positioning error per SMR before and after calibration (cf. Mao et al. Figs. 2a, 3a). "
          "Box: quartiles; whiskers: 1.5 IQR; ▲: mean. The fit's configurations"
          + ("; after: in grey, the held-out configurations." if has_held else "."), figures)

    # Figs. 2b / 3b: the 2-D maps, error of every configuration in measurement order
    fig, axes = _figure(2, 1, height=5.6, sharex=True)
    for ax, s, title in ((axes[0, 0], before, "(a) before: nominal kinematics"),
                         (axes[1, 0], after, f"(b) after: calibrated ({method})")):
        _held_bands(ax, held_index)
        for k in smrs:
            rows = data.smr == k
            series = _per_pose(s.errors.position_mm[rows], pose_index[rows], n_poses)
            ax.plot(np.arange(1, n_poses + 1), series, "o-", ms=2.8, lw=0.7, color=SMR_COLOURS[k],
                    label=labels[k])
        ax.set_ylabel("position error / mm")
        ax.set_title(title)
        ax.set_ylim(bottom=0, top=1.3 * np.nanmax(s.errors.position_mm))   # room for the legend
        _held_legend(ax, has_held)
    worst = int(np.argmax(after.errors.position_mm))
    right_half = pose_index[worst] + 1 > n_poses / 2          # label on the side with room
    axes[1, 0].annotate(f"max {after.errors.position_mm[worst]:.3f} mm\nconfiguration {int(data.pose[worst])}",
                        (pose_index[worst] + 1, after.errors.position_mm[worst]), xytext=(-7 if right_half else 7, 0),
                        textcoords="offset points", fontsize=8, va="center", ha="right" if right_half else "left")
    axes[1, 0].set_xlabel(POSE_AXIS)
    axes[1, 0].set_xlim(0, n_poses + 1)
    _save(fig, out, "position_map.png",
          "2-D map of the positioning error: every configuration in the order measured, per SMR, "
          "before and after (cf. Figs. 2b, 3b). Gaps: SMR not measured there.", figures)


def _plot_orientation(out: Path, before: _Set, after: _Set, method: str, complete_index: np.ndarray,
                      held_index: np.ndarray, n_poses: int, figures: list[_Figure]) -> None:
    has_held = bool(held_index.size)
    x = complete_index + 1
    mrad = 1e3
    # Figs. 2c / 3c: ISO 9283 Euler deviations, box charts before and after
    fig, axes = _figure(1, 2, height=3.4)
    for ax, s, title in ((axes[0, 0], before, "(a) before: nominal kinematics"),
                         (axes[0, 1], after, f"(b) after: calibrated ({method})")):
        e = s.errors.euler_rad[s.fit_complete] * mrad
        _boxes(ax, [e[:, j] for j in range(3)], [0, 1, 2], SMR_COLOURS)
        ax.set_xticks([0, 1, 2], EULER)
        ax.set_ylabel("orientation deviation / mrad")
        ax.set_title(title)
    _save(fig, out, "orientation_box.png",
          "Absolute orientation error as ISO 9283 Euler-angle deviations (paper eq. 4) before and "
          "after (cf. Figs. 2c, 3c); the frame of the three SMRs, fit configurations.", figures)

    # Figs. 2d / 3d: Euler deviations per configuration
    fig, axes = _figure(2, 1, height=5.4, sharex=True)
    for ax, s, title in ((axes[0, 0], before, "(a) before: nominal kinematics"),
                         (axes[1, 0], after, f"(b) after: calibrated ({method})")):
        _held_bands(ax, held_index)
        for j in range(3):
            ax.plot(x, s.errors.euler_rad[:, j] * mrad, "o-", ms=2.5, lw=0.7, color=SMR_COLOURS[j],
                    label=EULER[j])
        ax.set_ylabel("deviation / mrad")
        ax.set_title(title)
        ax.set_ylim(bottom=0, top=1.3 * max(float(s.errors.euler_rad.max()) * mrad, 1e-9))
        _held_legend(ax, has_held)
    axes[1, 0].set_xlabel(POSE_AXIS)
    axes[1, 0].set_xlim(0, n_poses + 1)
    _save(fig, out, "orientation_map.png",
          "2-D map of the ISO 9283 orientation deviation of every configuration with all three SMRs "
          "(cf. Figs. 2d, 3d). Spikes of |Δa| and |Δc| together that the log-map angle (next figure) "
          "does not show come from the Euler angles near their singularity, b ≈ ±90° (the paper's 75th "
          "point), not from the arm.", figures)

    # Fig. 4: the log-map orientation error, box and 2-D map before vs after
    fig, axes = _figure(1, 2, height=3.5, sharey=True, gridspec_kw={"width_ratios": [1, 2.6]})
    ax = axes[0, 0]
    b, a = before.errors.orient_rad[before.fit_complete] * mrad, after.errors.orient_rad[after.fit_complete] * mrad
    _boxes(ax, [b, a], [0, 1], [BEFORE, AFTER], log=True)
    ax.set_xticks([0, 1], ["before", "after"])
    ax.set_xlim(-0.6, 1.6)
    ax.set_ylabel("|log(R_mᵀ R_c)| / mrad")
    ax.set_title("(a) box chart (fit)")
    ax = axes[0, 1]
    _held_bands(ax, held_index)
    ax.semilogy(x, before.errors.orient_rad * mrad, "o-", ms=2.5, lw=0.7, color=BEFORE,
                label=f"before, RMS {np.sqrt(np.mean(b ** 2)):.3g} mrad")
    ax.semilogy(x, after.errors.orient_rad * mrad, "o-", ms=2.5, lw=0.7, color=AFTER,
                label=f"after, RMS {np.sqrt(np.mean(a ** 2)):.3g} mrad")
    ax.set_xlabel(POSE_AXIS)
    ax.set_xlim(0, n_poses + 1)
    low, high = ax.get_ylim()
    ax.set_ylim(low, high * (high / low) ** 0.25)     # a quarter decade more, for the legend
    ax.set_title("(b) 2-D map (log scale)")
    _held_legend(ax, has_held)
    _save(fig, out, "orientation_logmap.png",
          "Orientation error as the log-map angle |log(R_mᵀ R_c)| (paper eq. 5, Fig. 4), which has no "
          "Euler singularity; before vs after.", figures)


def _plot_conditions(out: Path, table: ComparisonTable, start: RobotModel, fit: Measurements,
                     n_smrs: int, figures: list[_Figure]) -> None:
    """Fig. 6: every condition's errors on the fit's readings, position per SMR and orientation."""
    models = [("0 nominal", start)] + [(c, r.model) for c, r in zip(table.columns[1:], table.results.values())]
    errors = [pose_errors(m, fit) for _, m in models]
    rows = 2 if n_smrs == 3 else 1
    fig, axes = _figure(rows, 1, height=3.4 * rows)
    width = 0.8 / n_smrs
    ax = axes[0, 0]
    for k in range(n_smrs):
        _boxes(ax, [e.position_mm[fit.smr == k] for e in errors],
               [c + (k - (n_smrs - 1) / 2) * width for c in range(len(models))],
               [SMR_COLOURS[k]] * len(models), width=0.85 * width, log=True)
        ax.plot([], [], "s", color=SMR_COLOURS[k], label=f"SMR {k + 1}")
    ax.set_xticks(range(len(models)), [n for n, _ in models])
    ax.set_ylabel("position error / mm (log)")
    ax.set_title("(a) absolute positioning error per condition (AP_i)")
    ax.legend(ncols=n_smrs, loc="upper right")
    if rows == 2:
        ax = axes[1, 0]
        for j in range(3):
            _boxes(ax, [e.euler_rad[:, j] * 1e3 for e in errors],
                   [c + (j - 1) * width for c in range(len(models))],
                   [SMR_COLOURS[j]] * len(models), width=0.85 * width, log=True)
            ax.plot([], [], "s", color=SMR_COLOURS[j], label=EULER[j])
        ax.set_xticks(range(len(models)), [n for n, _ in models])
        ax.set_ylabel("orientation deviation / mrad (log)")
        ax.set_title("(b) absolute orientation error per condition (AO_i), ISO 9283 Euler deviations")
        ax.legend(ncols=3, loc="upper right")
    _save(fig, out, "conditions_box.png",
          "Box charts of the absolute accuracy under every condition on the fit's readings (cf. Mao et "
          "al. Fig. 6); condition 0 is the nominal model, log scale.", figures)


def _plot_prediction(out: Path, p: PredictionLog, radius_mm: float | None, figures: list[_Figure]) -> None:
    fig, axes = _figure(1, 1, height=3.0)
    ax = axes[0, 0]
    n = np.arange(1, len(p.error_mm) + 1)
    floor = 1e-3
    y = np.maximum(p.error_mm, floor)
    ax.semilogy(n[p.first_in_pose], y[p.first_in_pose], "o", ms=3, color=BEFORE,
                label="first SMR of a configuration (aimed by the model)")
    ax.semilogy(n[~p.first_in_pose], y[~p.first_in_pose], "o", ms=2.5, color=AFTER, alpha=0.7,
                label="following SMRs (aimed by the offset found)")
    if radius_mm:
        ax.axhline(radius_mm, color="black", ls="--", lw=1, label=f"first search radius {radius_mm:g} mm")
    ax.set_xlabel("reading, in the order measured")
    ax.set_ylabel("prediction error / mm")
    ax.set_title("How far the cell's prediction was from the SMR it found")
    ax.legend(loc="upper right", ncols=3 if radius_mm else 2)
    ax.set_ylim(top=max(float(y.max()), radius_mm or 0) * 6)
    _save(fig, out, "prediction.png",
          "Prediction error of the tracker search for every reading kept: the distance between where "
          "the cell aimed the tracker and where the SMR was. The first configurations use the plan's "
          "layout guess; a registration, then refits, follow as readings come in.", figures)


# ------------------------------------------------------------------------------------ page

def _e(text: object) -> str:
    return html.escape(str(text))


def _num(v: float | None, digits: int = 4) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    return f"{v:.{digits}g}"


def _table(head: Sequence[str], rows: Sequence[Sequence[str]], align: str = "l",
           row_class: Callable[[int], str] | None = None, raw: bool = False) -> str:
    """An HTML table. ``align``: one letter per column, ``l`` text, ``w`` wrapping text, ``r``
    numbers (columns past its end are numbers). ``raw``: cells are already HTML."""
    cls = {"l": " class=l", "w": " class=w", "r": ""}

    def cell(tag: str, j: int, c: str) -> str:
        return f"<{tag}{cls[align[j]] if j < len(align) else ''}>{c}</{tag}>"
    out = ['<div class="scroll"><table><thead><tr>' + "".join(cell("th", j, _e(h)) for j, h in enumerate(head))
           + "</tr></thead><tbody>"]
    for i, r in enumerate(rows):
        rc = row_class(i) if row_class else ""
        out.append(f"<tr{f' class={rc}' if rc else ''}>"
                   + "".join(cell("td", j, c if raw else _e(c)) for j, c in enumerate(r)) + "</tr>")
    return "\n".join(out) + "</tbody></table></div>"


def _img(f: _Figure, number: int) -> str:
    w, h = f.size_px
    return (f'<figure id="fig-{_e(f.name[:-4])}"><img src="{_e(f.name)}" width="{w}" height="{h}" '
            f'alt="{_e(f.caption)}"><figcaption><b>Figure {number}.</b> {_e(f.caption)}</figcaption></figure>')


def _when(ns: int | None) -> str:
    if ns is None:
        return "–"
    return dt.datetime.fromtimestamp(ns / 1e9).astimezone().isoformat(sep=" ", timespec="seconds")


def _duration(s: float) -> str:
    if s < 120:
        return f"{s:.1f} s"
    return f"{int(s // 3600)} h {int(s % 3600 // 60):02d} min" if s >= 3600 else f"{s / 60:.1f} min"


def _improvement(before: float, after: float) -> str:
    return "–" if before <= 0 else f"{100 * (1 - after / before):.1f} %"


def _accuracy_tables(sets: list[tuple[str, Metrics]], n_smrs: int) -> str:
    head = ["data set", "configurations", "readings", "RMSE / mm", "max / mm",
            *[f"RMSE SMR {k + 1} / mm" for k in range(n_smrs)], *[f"F{k + 1} / mm²" for k in range(n_smrs)],
            "RMSE(φ) / mm"]
    rows = [[name, str(m.n_poses), str(m.n_readings), _num(m.rmse_mm), _num(m.max_mm),
             *[_num(v) for v in m.smr_rmse_mm], *[_num(v) for v in m.F_mm2], _num(m.rmse_phi_mm)]
            for name, m in sets]
    text = "<h3>Position</h3>" + _table(head, rows)
    if n_smrs == 3:
        head = ["data set", "log-map RMS / mrad", "log-map max / mrad",
                *[f"{a} RMS / mrad" for a in ("|Δa|", "|Δb|", "|Δc|")],
                *[f"{a} max / mrad" for a in ("|Δa|", "|Δb|", "|Δc|")]]
        rows = [[name, _num(None if m.orient_rms_rad is None else m.orient_rms_rad * 1e3),
                 _num(None if m.orient_max_rad is None else m.orient_max_rad * 1e3),
                 *(["–"] * 3 if m.euler_rms_rad is None else [_num(v * 1e3) for v in m.euler_rms_rad]),
                 *(["–"] * 3 if m.euler_max_rad is None else [_num(v * 1e3) for v in m.euler_max_rad])]
                for name, m in sets]
        text += "<h3>Orientation (configurations with all three SMRs)</h3>" + _table(head, rows)
    return text


def _comparison_html(table: ComparisonTable, method: str) -> str:
    best_cols = range(1, len(table.columns))
    head = ["quantity", *table.columns]
    body = []
    for name, values in table.rows:
        if all(v is None for v in values):
            continue                     # e.g. orientation with fewer than three SMRs
        finite = [(values[j], j) for j in best_cols if values[j] is not None]
        best = min(finite)[1] if finite else -1
        cells = [_e(name)]
        for j, v in enumerate(values):
            text = _e(_num(v))
            cells.append(f'<span class="best">{text}</span>' if j == best else text)
        body.append(cells)
    mine = [j for j, c in enumerate(table.columns) if c.split(" ", 1)[-1] == method]
    note = (f"<p class=note>Bold: the best calibrated value of each row. This campaign's result is "
            f"condition {_e(table.columns[mine[0]])}.</p>" if mine else "")
    return _table(head, body, raw=True) + note


def _parameter_html(rows: list[ParameterRow], base_matrix: np.ndarray) -> str:
    def fmt(v: float, unit: str, sign: bool = False) -> str:
        return f"{v:{'+' if sign else ''}.{5 if unit == 'deg' else 4}f}"
    body = [[_e(r.name), r.unit, fmt(r.nominal, r.unit), fmt(r.calibrated, r.unit), fmt(r.change, r.unit, True),
             "–" if r.std is None else f"{r.std:.2g}", r.status, _e(r.reason)] for r in rows]
    head = ["parameter", "unit", "nominal", "calibrated", "change", "1-sigma", "status", "reason held"]
    table = _table(head, body, align="llrrrrlw", row_class=lambda i: "fixed" if rows[i].status == "fixed" else "", raw=True)
    base = _table(["tracker ← base", "x axis", "y axis", "z axis", "origin / mm"],
                  [[f"row {i + 1}", *[f"{v:.9f}" for v in base_matrix[i, :3]], f"{base_matrix[i, 3]:.4f}"]
                   for i in range(3)])
    identified = sum(r.status == "identified" for r in rows)
    return (f"<p>{identified} of {len(rows)} candidate parameters identified; the other {len(rows) - identified} "
            "are linearly dependent on them at this data set and were held at their start values (the "
            "reason names the combination): nominal, or for an SMR coordinate its registered location. Lengths in mm, angles in degrees; 1-sigma from σ̂²(JᵀJ)⁻¹ at "
            "the solution. Joint and SMR rows compare with the robot file. The base has no nominal value "
            "(the robot file's base is only a guess): its rows give the step from the base registered with "
            "the nominal kinematics to the calibrated one, B = B₀·[Exp(r) | t] (t in mm, r in degrees about "
            "the robot's base axes) — the coordinates its 1-sigma refers to.</p>"
            + table + "<h3>Calibrated base frame (tracker ← robot base)</h3>" + base)


def _facts_html(f: CampaignFacts, data: Measurements, n_smrs: int) -> str:
    counts = {int(p): int(c) for p, c in zip(*np.unique(data.pose, return_counts=True))}
    incomplete = sorted(p for p, c in counts.items() if c < n_smrs)
    span = (f.ended_ns - f.started_ns) / 1e9 if f.started_ns is not None and f.ended_ns is not None else None
    rows = [
        ["campaign", f.campaign],
        ["started", _when(f.started_ns)], ["last reading", _when(f.ended_ns)],
        ["duration (first message to last reading)", "–" if span is None else _duration(span)],
        ["recording time (sum over segments)", _duration(f.recording_s)],
        ["tracker time of the readings kept", _duration(f.tracker_s)],
        ["segments (one per run of the sequencer)", f"{len(f.segments)}: {', '.join(f.segments)}"],
        ["configurations measured / planned", f"{f.measured} / {f.configurations}"],
        ["configurations skipped (no SMR read)", str(len(f.skipped_poses))],
        ["configurations missing some SMRs", str(len(incomplete)) + (f": {', '.join(map(str, incomplete))}"
                                                                    if incomplete else "")],
        ["SMR readings", str(f.readings)],
        ["retries (failed attempts)", str(f.retries) + (" — " + ", ".join(f"{k}: {v}" for k, v in
                                                                          sorted(f.retry_reasons.items()))
                                                        if f.retry_reasons else "")],
    ]
    text = _table(["fact", "value"], rows, align="lw")
    text += "<h3>Skipped configurations</h3>"
    text += (_table(["configuration", "reason"], [[str(p), r] for p, r in sorted(f.skipped_poses.items())], align="rw")
             if f.skipped_poses else "<p>None: every configuration gave at least one reading.</p>")
    text += "<h3>SMRs given up on</h3>"
    text += (_table(["configuration", "SMR", "reason"], [[str(p), str(s), r] for (p, s), r in sorted(f.skipped_smrs.items())],
                    align="rrw") if f.skipped_smrs else "<p>None: every SMR was read where it was asked for.</p>")
    if f.incidents:
        text += "<h3>Incidents</h3>" + _table(["time", "event", "detail"],
                                              [[_when(t), k, d] for t, k, d in f.incidents], align="llw")
    return text


def _prediction_html(p: PredictionLog, radius_mm: float | None) -> str:
    rows = []
    for name, mask in (("all readings", np.ones_like(p.first_in_pose)),
                       ("first SMR of a configuration", p.first_in_pose),
                       ("following SMRs", ~p.first_in_pose)):
        e = p.error_mm[mask]
        if not e.size:
            continue
        beyond = "–" if not radius_mm else str(int((e > radius_mm).sum()))
        rows.append([name, str(e.size), _num(float(np.median(e)), 3), _num(float(np.percentile(e, 95)), 3),
                     _num(float(e.max()), 3), beyond])
    return _table(["readings", "count", "median / mm", "95 % / mm", "max / mm", "beyond the first radius"], rows)


def _solver_html(c: CalibrationFile) -> str:
    s, mm = c.solver, c.solver.minimax
    rows = [["method", c.method], ["converged", str(s.converged)],
            ["iterations", str(s.iterations)],
            ["solver time", f"{s.time_s * 1e3:.0f} ms"],
            ["condition number of the identified set", _num(s.condition_number)]]
    if mm is not None:
        rows.append(["minimax active set (SMRs)", ", ".join(map(str, mm.active_set))])
        rows.append(["KKT residual (relative)", _num(mm.kkt_residual, 3)])
        rows.append(["QP solver, SQP iterations", f"{mm.qp_solver}, {mm.sqp_iterations}"])
    text = _table(["item", "value"], rows, align="ll")
    cons = [] if mm is None else mm.distance_constraints
    if cons:
        text += "<h3>Distance-invariance constraints (eqs. 8–9)</h3>" + _table(
            ["SMR pair", "measured distance / mm", "tolerance τ / mm", "model − measured / mm"],
            [[f"{a}–{b}", f"{d.measured_mm:.4f}", _num(d.tolerance_mm, 3), _num(d.deviation_mm, 3)]
             for d in cons for a, b in [d.smrs]])
    return text


CSS = """
body{font:14px/1.45 "DejaVu Sans",system-ui,sans-serif;color:#1d2329;margin:0;background:#eef0f3}
main{max-width:1180px;margin:0 auto;padding:20px 28px 40px;background:#fff;box-sizing:border-box}
h1{font-size:23px;margin:4px 0 2px}h2{font-size:18px;border-bottom:2px solid #dfe3e8;padding-bottom:3px;margin:34px 0 10px}
h3{font-size:15px;margin:18px 0 6px}.sub{color:#5b6570;margin:0 0 12px}
nav{font-size:13px;margin:8px 0 14px}nav a{margin-right:14px;color:#1f6fb2;text-decoration:none}
.cards{display:grid;grid-template-columns:repeat(auto-fit,minmax(160px,1fr));gap:10px;margin:10px 0}
.card{border:1px solid #dfe3e8;border-radius:6px;padding:8px 12px;background:#fafbfc}
.card b{display:block;font-size:17px;font-weight:600;white-space:nowrap}.card span{color:#5b6570;font-size:12px}
.scroll{overflow-x:auto;margin:8px 0 12px;max-width:100%}
table{border-collapse:collapse;font-size:12.5px;font-variant-numeric:tabular-nums}
th,td{border:1px solid #dfe3e8;padding:3px 7px;text-align:right;white-space:nowrap;vertical-align:top}
th{background:#f0f2f5;font-weight:600;white-space:normal;vertical-align:bottom}.l{text-align:left}
.w{text-align:left;white-space:normal;min-width:16em}
tr.fixed td{color:#7a838c;background:#fafafa}.best{font-weight:700;color:#135a1f}
figure{margin:14px 0 22px}figure img{display:block;box-sizing:border-box;max-width:100%;height:auto;border:1px solid #e6e8eb}
figcaption{color:#4b5560;font-size:12.5px;margin-top:4px}.note{color:#5b6570;font-size:13px}
a{color:#1f6fb2}
"""


def _write_page(out: Path, nominal: RobotModel, start: RobotModel, data: Measurements, held: np.ndarray,
                cal: CalibrationFile, rows: list[ParameterRow], facts: CampaignFacts | None) -> list[str]:
    import matplotlib
    out.mkdir(parents=True)
    n_smrs = cal.model.n_smrs
    model = cal.model
    fit_rows = ~np.isin(data.pose, held)
    fit, test = data.select(fit_rows), data.select(~fit_rows)
    ids = data.pose_ids()
    # x axis of the 2-D maps: the plan's order, so a configuration that gave nothing is a gap
    planned = [int(p) for p in facts.plan_ids] if facts is not None else []
    known = set(planned)
    order = planned + [int(p) for p in ids if int(p) not in known]
    index_of = {p: i for i, p in enumerate(order)}
    pose_index = np.array([index_of[int(p)] for p in data.pose])
    held_index = np.array([index_of[int(p)] for p in held], dtype=int)
    e_before, e_after = pose_errors(start, data), pose_errors(model, data)
    complete_index = np.array([index_of[int(p)] for p in e_after.complete_pose_ids], dtype=int)
    fit_complete = ~np.isin(e_after.complete_pose_ids, held)
    before, after = _Set(e_before, fit_rows, fit_complete), _Set(e_after, fit_rows, fit_complete)
    m_before, m_after = evaluate(start, fit), evaluate(model, fit)
    m_test = (evaluate(start, test), evaluate(model, test)) if len(test) else None

    figures: list[_Figure] = []
    table: ComparisonTable | None = None
    compare_error = ""
    try:
        table = compare(nominal, data, holdout=[int(p) for p in held] or 0)
    except Exception as err:   # the page must still be written: the result itself is on disk
        log.warning("comparison of the methods failed: %s", err)
        compare_error = f"{type(err).__name__}: {err}"
    with matplotlib.rc_context(dict(STYLE)):
        _plot_position(out, data, n_smrs, before, after, cal.method, held_index, pose_index, len(order), figures)
        if n_smrs == 3 and complete_index.size:
            _plot_orientation(out, before, after, cal.method, complete_index, held_index, len(order), figures)
        if table is not None:
            plot_comparison(table, str(out / "compare.png"))
            figures.append(_Figure("compare.png", "F_i, the sum of squared errors of each SMR, under every "
                                   "condition (Mao et al. Fig. 5).", _png_size(out / "compare.png")))
            _plot_conditions(out, table, start, fit, n_smrs, figures)
        if facts is not None and facts.prediction is not None and facts.prediction.error_mm.size:
            _plot_prediction(out, facts.prediction, facts.search_radius_mm, figures)
    fig = {f.name: (i + 1, f) for i, f in enumerate(figures)}

    def show(name: str) -> str:
        return _img(fig[name][1], fig[name][0]) if name in fig else ""

    title = f"Calibration report — {nominal.name}"
    campaign = facts.campaign if facts else cal.path.parent.name
    cards = [(f"{_num(m_before.rmse_mm, 3)} → {_num(m_after.rmse_mm, 3)} mm",
              f"position RMSE, fit ({_improvement(m_before.rmse_mm, m_after.rmse_mm)} better)"),
             (f"{_num(m_after.max_mm, 3)} mm", f"max position error after (before {_num(m_before.max_mm, 3)})"),
             (f"{_num(m_after.rmse_phi_mm, 3)} mm", "RMSE(φ) after, the minimax objective")]
    if m_test:
        cards.append((f"{_num(m_test[1].rmse_mm, 3)} mm", f"held-out RMSE ({m_test[1].n_poses} configurations)"))
    else:
        cards.append(("none", "configurations held out"))
    if m_after.orient_rms_rad is not None and m_before.orient_rms_rad is not None:
        cards.append((f"{_num(m_after.orient_rms_rad * 1e3, 3)} mrad",
                      f"orientation RMS after ({_improvement(m_before.orient_rms_rad, m_after.orient_rms_rad)} better)"))
    if facts:
        cards.append((f"{facts.measured} / {facts.configurations}",
                      f"configurations measured; {facts.retries} retries"))
    sections = [("summary", "Summary"), ("positioning", "Positioning"), ("orientation", "Orientation"),
                ("heldout", "Held-out"), ("comparison", "Methods compared"), ("parameters", "Parameters"),
                ("campaign", "Campaign"), ("solver", "Solver"), ("files", "Files")]
    nav = "".join(f'<a href="#{i}">{_e(t)}</a>' for i, t in sections)
    page = [f'<!doctype html><html lang="en"><head><meta charset="utf-8"><title>{_e(title)}</title>'
            f'<meta name="viewport" content="width=device-width, initial-scale=1"><style>{CSS}</style></head><body><main>',
            f"<h1>{_e(title)}</h1><p class=sub>campaign {_e(campaign)} · method <b>{_e(cal.method)}</b> · "
            f"{len(ids)} configurations with readings, {len(held)} held out · {len(data)} SMR readings · "
            f"{n_smrs} SMR{'s' if n_smrs > 1 else ''}</p><nav>{nav}</nav>",
            '<section id="summary"><h2>Summary</h2><div class="cards">'
            + "".join(f"<div class=card><b>{_e(v)}</b><span>{_e(k)}</span></div>" for v, k in cards) + "</div>",
            "<p class=note>Before: the nominal kinematics with base and SMRs registered to the readings (the "
            "solver's start). After: the calibrated model. Fit: the configurations the calibration used.</p>",
            _accuracy_tables([("before (nominal), fit", m_before), (f"after ({cal.method}), fit", m_after)]
                             + ([("before (nominal), held out", m_test[0]),
                                 (f"after ({cal.method}), held out", m_test[1])] if m_test else []), n_smrs),
            "</section>",
            '<section id="positioning"><h2>Positioning accuracy (Figs. 2–3 a, b)</h2>',
            show("position_box.png"), show("position_map.png"), "</section>",
            '<section id="orientation"><h2>Orientation accuracy (Figs. 2–3 c, d and Fig. 4)</h2>']
    if "orientation_box.png" in fig:
        page += [show("orientation_box.png"), show("orientation_map.png"), show("orientation_logmap.png")]
    else:
        page.append(f"<p>Orientation needs all three SMRs of a configuration; this robot has {n_smrs} SMR"
                    f"{'s' if n_smrs > 1 else ''}" + (" or no configuration had all three." if n_smrs == 3 else ".")
                    + "</p>")
    page.append("</section>")
    page.append('<section id="heldout"><h2>Held-out configurations</h2>')
    if m_test:
        page.append(f"<p>{m_test[1].n_poses} configurations ({', '.join(map(str, held))}) were kept out of the "
                    "fit: their errors say how the model does where it was not fitted.</p>"
                    + _accuracy_tables([("before (nominal)", m_test[0]), (f"after ({cal.method})", m_test[1])], n_smrs))
    else:
        page.append("<p>None: no configuration was held out (the plan's <code>holdout:</code> is empty or none "
                    "of its configurations was measured), so every error on this page is the fit's own and "
                    "flatters the model.</p>")
    page.append("</section>")
    page.append('<section id="comparison"><h2>Methods compared (Table 3, Figs. 5–6)</h2>')
    if table is not None:
        page.append("<p>Every condition of the paper fitted to these readings: 0 nominal, 1–3 one SMR each, 4 the "
                    "sum of squares, 5 minimax (max F_i, this paper), 6 pose errors. F_i, RMSE(φ) and orientation "
                    "on the fit's readings" + ("; held-out rows on the held-out configurations" if m_test else "")
                    + ".</p>" + _comparison_html(table, cal.method))
        page += [show("compare.png"), show("conditions_box.png")]
    else:
        page.append(f"<p>The comparison could not be made: {_e(compare_error)}</p>")
    page.append("</section>")
    page.append('<section id="parameters"><h2>Parameters</h2>' + _parameter_html(rows, model.base) + "</section>")
    page.append('<section id="campaign"><h2>Campaign</h2>')
    if facts is not None:
        page.append(_facts_html(facts, data, n_smrs))
        if facts.prediction is not None and facts.prediction.error_mm.size:
            page.append("<h3>Prediction error of the tracker search</h3>"
                        + _prediction_html(facts.prediction, facts.search_radius_mm) + show("prediction.png"))
    else:
        page.append("<p>No campaign record: these readings did not come from a campaign.</p>")
    page.append("</section>")
    page.append('<section id="solver"><h2>Solver</h2>' + _solver_html(cal) + "</section>")
    page.append('<section id="files"><h2>Files</h2><ul>'
                + "".join(f'<li><a href="../{n}">{n}</a> — {_e(d)}</li>' for n, d in FILES
                          if (out.parent / n).is_file())
                + "</ul></section></main></body></html>")
    (out / "index.html").write_text("\n".join(page), encoding="utf-8")
    return [f.name for f in figures]
