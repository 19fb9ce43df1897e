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
``solver.compare.plot_comparison`` as ``cell compare`` draws it. The page itself is the Jinja2
template ``templates/report.html.j2`` (autoescaped: no campaign's text becomes markup); this
module gathers what it shows as text and tables.
"""
from __future__ import annotations

import datetime as dt
import logging
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Sequence

import numpy as np

from solver.calibrate import nominal_like
from solver.compare import ComparisonTable, plot_comparison
from solver.document import (Best, Cards, Code, Document, Figure, Heading, Section, Strong, Table, Text, folder_files,
                             render_html)
from solver.exports import CalibrationFile, Exports, ParameterRow, write_exports
from solver.measurements import Measurements
from solver.metrics import Metrics, PoseErrors, evaluate, pose_errors
from solver.model import RobotModel
from solver.registration import register
from solver.kinematics import point_positions
from solver.residual import corrected_readings
from solver.uncertainty import coverage

log = logging.getLogger(__name__)

# One look for every figure: WIDE inches, shown on the page at SCREEN_DPI (~1150 px, the page's
# column width) and printed in the PDF at their size in inches (A4 landscape); one PNG for both,
# drawn once at DPI, print resolution (a second drawing would double the figures' cost).
SCREEN_DPI = 110
DPI = 150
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
PDF = "report.pdf"
ORIENTATION_FIGURES = ("orientation_box.png", "orientation_map.png", "orientation_logmap.png")
# what the files of a campaign directory are (the Files section lists every file there is)
FILES = MappingProxyType({
    "plan.yaml": "the plan, frozen when the campaign was created",
    "robot.yaml": "the plan's robot model, frozen with it",
    "run.yaml": "the run options the campaign was created with",
    "cell.yaml": "the cell config the campaign was created with",
    "campaign.yaml": "id, cell, state, segments (informational; the MCAP segments are the record)",
    "campaign.lock": "who drives the campaign (the lock's holder)",
    "log/*.mcap": "MCAP segment of the record, one per run of the sequencer (opens in Foxglove)",
    "measurements.csv": "every SMR reading of the campaign (the export of the record)",
    "calibration.yaml": "the calibration result (kincell.calibration/1)",
    "comparison.yaml": "every method on the same readings (the Methods compared section)",
    "calibration.urdf": "the calibrated arm as URDF (metres; root link: the tracker)",
    "parameters.csv": "the parameter table of this report",
    "dh_table.csv": "the DH / MDH table: nominal, calibrated, deviation per joint; base and SMR rows",
    "ur_kinematics.yaml": "Universal Robots' kinematics file for ur_description (a UR only)",
    "recalibration.yaml": "cell recalibrate's verdict and drift table",
    "compare.csv": "cell compare's table", "compare.md": "cell compare's table (Markdown)",
    "compare.png": "cell compare's figure",
    "iso9283/*": "the ISO 9283 page (cell iso9283 --report)",
})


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
    prediction: PredictionLog | None = None
    # records that failed their integrity check, left out and measured again:
    # (segment, byte offset, what it was, what failed)
    damaged: list[tuple[str, int, str, str]] = field(default_factory=list)
    unverified_segments: list[str] = field(default_factory=list)   # written before seals existed


@dataclass(frozen=True)
class ReportFiles:
    page: Path
    figures: list[Path]
    exports: Exports
    pdf: Path


@dataclass(frozen=True)
class _Set:
    """One model's errors on the campaign's readings, with the held-out configurations marked."""

    errors: PoseErrors
    fit_rows: np.ndarray        # (N,) bool: reading used by the fit
    fit_complete: np.ndarray    # (P3,) bool: complete pose used by the fit


def write_outputs(directory: Path, nominal: RobotModel, data: Measurements, calibration: CalibrationFile,
                  facts: CampaignFacts | None = None, comparison: ComparisonTable | None = None,
                  no_comparison: str = "", identity: Section | None = None) -> ReportFiles:
    """The exports next to calibration.yaml and ``directory/report/`` — index.html and report.pdf
    from one document, and the figures — replaced whole, so no figure of an earlier report
    survives a regeneration. ``comparison``: every method on these readings as the solve wrote
    it (``solver.compare.load_comparison``; nothing is fitted here), or None and
    ``no_comparison`` saying why the page has none; ``identity``: what made the campaign (the
    first section; ``cell.identity``)."""
    directory = Path(directory)
    nominal = nominal_like(nominal, calibration.model)      # the same joint-error terms, at zero
    held = np.intersect1d(np.asarray(calibration.holdout_poses, dtype=int), data.pose)
    fit = data.select(~np.isin(data.pose, held))
    start = register(nominal, fit)          # the solver's own start: the "before" of every figure
    exports = write_exports(directory, nominal, start, calibration)
    final = directory / "report"
    tmp = directory / f".report.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        doc = _write_page(tmp, nominal, start, data, held, calibration, exports.rows, facts, comparison,
                          no_comparison, identity)
        write_document(doc, tmp)
        figures = [f.name for _, f in doc.figures()]
        old = directory / f".report.old-{os.getpid()}"
        if final.exists():
            final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return ReportFiles(page=final / "index.html", figures=[final / f for f in figures], exports=exports,
                       pdf=final / PDF)


def write_document(doc: Document, out: Path) -> None:
    """``out/index.html`` and ``out/report.pdf``, both from ``doc`` (its figures already in ``out``)."""
    from solver.pdf import write_pdf
    (out / "index.html").write_text(render_html(doc), encoding="utf-8")
    write_pdf(doc, out / PDF, out)


# ------------------------------------------------------------------------------------ figures

def _figure(rows: int = 1, cols: int = 1, height: float = 3.6, **kw):
    from matplotlib.figure import Figure as MplFigure
    fig = MplFigure(figsize=(WIDE, height), dpi=DPI, layout="constrained")
    return fig, fig.subplots(rows, cols, squeeze=False, **kw)


def _png_size(path: Path) -> tuple[int, int]:
    """Width and height from a PNG's IHDR chunk (the page gives every image its size, so the
    layout does not jump while images load)."""
    head = path.read_bytes()[:24]
    if head[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError(f"{path} is not a PNG")
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def _save(fig, out: Path, name: str, caption: str, figures: list[Figure]) -> None:
    figures.append(figure_file(fig, out / name, caption))


def figure_file(fig, path: Path, caption: str, dpi: float | None = None) -> Figure:
    """Save ``fig`` as ``path`` (PNG at ``dpi``, else DPI; None: ``path`` is already written at
    that resolution) and describe it for a document: the page shows it at SCREEN_DPI, the PDF
    at its size in inches."""
    dpi = dpi or DPI
    if fig is not None:
        _write_png(fig, path, dpi)
    w, h = _png_size(path)
    return Figure(path.name, caption, (w, h), (round(w * SCREEN_DPI / dpi), round(h * SCREEN_DPI / dpi)))


def _write_png(fig, path: Path, dpi: float) -> None:
    """``fig`` as an opaque RGB PNG: no alpha channel, which the PDF would carry as a second
    image (fpdf2 splits it off and compresses it apart: a third of the PDF's image work)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from PIL import Image
    fig.set_dpi(dpi)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    Image.fromarray(np.asarray(canvas.buffer_rgba())[..., :3]).save(path, format="png")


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
                   figures: list[Figure]) -> None:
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
                      held_index: np.ndarray, n_poses: int, figures: list[Figure]) -> None:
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
                     n_smrs: int, figures: list[Figure]) -> None:
    """Fig. 6: every condition's errors on the fit's readings, position per SMR and orientation."""
    models = [("0 nominal", start)] + list(zip(table.columns[1:], table.models.values()))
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


def _plot_prediction(out: Path, p: PredictionLog, radius_mm: float | None, figures: list[Figure]) -> None:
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
# The page is solver/templates/report.html.j2 (Jinja2, autoescaped: no text of a campaign can
# inject markup); the functions below only gather what it shows, as text and tables.

def _num(v: float | None, digits: int = 4) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    return f"{v:.{digits}g}"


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


def _accuracy_tables(sets: list[tuple[str, Metrics]], n_smrs: int) -> list[tuple[str, Table]]:
    """(heading, table): position, and orientation when there are three SMRs."""
    head = ["data set", "configurations", "readings", "RMSE / mm", "max / mm",
            *[f"RMSE SMR {k + 1} / mm" for k in range(n_smrs)], *[f"F{k + 1} / mm²" for k in range(n_smrs)],
            "RMSE(φ) / mm"]
    rows = [[name, str(m.n_poses), str(m.n_readings), _num(m.rmse_mm), _num(m.max_mm),
             *[_num(v) for v in m.smr_rmse_mm], *[_num(v) for v in m.F_mm2], _num(m.rmse_phi_mm)]
            for name, m in sets]
    tables = [("Position", Table(head, rows))]
    if n_smrs == 3:
        head = ["data set", "log-map RMS / mrad", "log-map max / mrad",
                *[f"{a} RMS / mrad" for a in ("|Δa|", "|Δb|", "|Δc|")],
                *[f"{a} max / mrad" for a in ("|Δa|", "|Δb|", "|Δc|")]]
        rows = [[name, _num(None if m.orient_rms_rad is None else m.orient_rms_rad * 1e3),
                 _num(None if m.orient_max_rad is None else m.orient_max_rad * 1e3),
                 *(["–"] * 3 if m.euler_rms_rad is None else [_num(v * 1e3) for v in m.euler_rms_rad]),
                 *(["–"] * 3 if m.euler_max_rad is None else [_num(v * 1e3) for v in m.euler_max_rad])]
                for name, m in sets]
        tables.append(("Orientation (configurations with all three SMRs)", Table(head, rows)))
    return tables


def _comparison_table(table: ComparisonTable, method: str) -> tuple[Table, str | None]:
    """Every condition's values, the best calibrated one of each row marked; and the column of
    this campaign's method, if it is one of them."""
    best_cols = range(1, len(table.columns))
    body = []
    for name, values in table.rows:
        if all(v is None for v in values):
            continue                     # e.g. orientation with fewer than three SMRs
        finite = [(values[j], j) for j in best_cols if values[j] is not None]
        best = min(finite)[1] if finite else -1
        body.append([name, *(Best(_num(v)) if j == best else _num(v) for j, v in enumerate(values))])
    mine = [c for c in table.columns if c.split(" ", 1)[-1] == method]
    return Table(["quantity", *table.columns], body), (mine[0] if mine else None)


def _parameter_tables(rows: list[ParameterRow], base_matrix: np.ndarray) -> tuple[Table, Table]:
    """The parameter table (held rows greyed) and the calibrated base frame."""
    def fmt(v: float, unit: str, sign: bool = False) -> str:
        return f"{v:{'+' if sign else ''}.{5 if unit == 'deg' else 4}f}"
    body = [[r.name, r.unit, fmt(r.nominal, r.unit), fmt(r.calibrated, r.unit), fmt(r.change, r.unit, True),
             "–" if r.std is None else f"{r.std:.2g}", r.status, r.reason] for r in rows]
    head = ["parameter", "unit", "nominal", "calibrated", "change", "1-sigma", "status", "reason held"]
    table = Table(head, body, align="llrrrrlw", row_classes=["fixed" if r.status == "fixed" else "" for r in rows])
    base = Table(["tracker ← base", "x axis", "y axis", "z axis", "origin / mm"],
                  [[f"row {i + 1}", *[f"{v:.9f}" for v in base_matrix[i, :3]], f"{base_matrix[i, 3]:.4f}"]
                   for i in range(3)])
    return table, base


def _facts_tables(f: CampaignFacts, data: Measurements, n_smrs: int) -> dict[str, Table | None]:
    """The campaign's facts, what was skipped or given up on, and the incidents (None: none)."""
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
        ["damaged records (left out, measured again)", str(len(f.damaged))],
    ]
    if f.unverified_segments:
        rows.append(["segments without seals (read unverified)", ", ".join(f.unverified_segments)])
    return {
        "facts": Table(["fact", "value"], rows, align="lw"),
        "skipped_poses": Table(["configuration", "reason"], [[str(p), r] for p, r in sorted(f.skipped_poses.items())],
                                align="rw") if f.skipped_poses else None,
        "skipped_smrs": Table(["configuration", "SMR", "reason"],
                               [[str(p), str(s), r] for (p, s), r in sorted(f.skipped_smrs.items())],
                               align="rrw") if f.skipped_smrs else None,
        "damaged": Table(["segment", "offset", "record", "problem"],
                          [[seg, str(off), what, problem] for seg, off, what, problem in f.damaged],
                          align="lrlw") if f.damaged else None,
    }


def _prediction_table(p: PredictionLog, radius_mm: float | None) -> Table:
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
    return Table(["readings", "count", "median / mm", "95 % / mm", "max / mm", "beyond the first radius"], rows)


def _solver_tables(c: CalibrationFile) -> tuple[Table, Table | None]:
    """What the solver did, and the minimax distance-invariance constraints (None: none)."""
    s, mm = c.solver, c.solver.minimax
    rows = [["method", c.method], ["converged", str(s.converged)],
            ["iterations", str(s.iterations)],
            ["solver time", f"{s.time_s * 1e3:.0f} ms"],
            ["condition number of the identified set", _num(s.condition_number)]]
    if mm is not None:
        rows.append(["minimax active set (SMRs)", ", ".join(map(str, mm.active_set))])
        rows.append(["KKT residual (relative)", _num(mm.kkt_residual, 3)])
        rows.append(["QP solver, SQP iterations", f"{mm.qp_solver}, {mm.sqp_iterations}"])
    cons = [] if mm is None else mm.distance_constraints
    constraints = Table(
        ["SMR pair", "measured distance / mm", "tolerance τ / mm", "model − measured / mm"],
        [[f"{a}–{b}", f"{d.measured_mm:.4f}", _num(d.tolerance_mm, 3), _num(d.deviation_mm, 3)]
         for d in cons for a, b in [d.smrs]]) if cons else None
    return Table(["item", "value"], rows, align="ll"), constraints


def _part_base(name: str, known: set[str]) -> tuple[str, str] | None:
    """The candidate ``name`` adds one part to, and that part: ``compliance+residual`` adds
    residual to ``compliance``; a physical model other than geometric replaces geometric."""
    if "+" in name:
        base, part = name.rsplit("+", 1)
    elif name != "geometric":
        base, part = "geometric", name
    else:
        return None
    return (base, part) if base in known else None


def _model_section(cal: CalibrationFile) -> Section:
    """The model section: the combination, auto's cross-validation table with why the chosen
    one won and what each part contributes (the CV RMSE it takes off its base), the residual."""
    name = cal.combination or ("compliance" if cal.model.compliance is not None else "geometric")
    out: dict[str, Any] = {"selection": None, "contributions": None, "reason": "", "rule": "", "residual": None}
    sel = cal.selection
    if sel is not None:
        best = min(c.cv_rmse_mm for c in sel.candidates)
        out["selection"] = Table(
            ["model", "CV RMSE / mm", "spread / mm", "std. error / mm", "folds / mm", "parameters", "effective", "time / s"],
            [[Best(c.model) if c.model == sel.chosen else c.model,
              Best(f"{c.cv_rmse_mm:.4f}") if c.cv_rmse_mm == best else f"{c.cv_rmse_mm:.4f}",
              f"{c.cv_std_mm:.4f}", f"{c.cv_se_mm:.4f}", " ".join(f"{v:.4f}" for v in c.fold_rmse_mm),
              str(c.parameters), f"{c.effective_parameters:.1f}", f"{c.time_s:.2f}"] for c in sel.candidates],
            align="l")
        scores = {c.model: c for c in sel.candidates}
        rows = []
        for c in sel.candidates:
            pair = _part_base(c.model, set(scores))
            if pair is None:
                continue
            base = scores[pair[0]]
            gain = base.cv_rmse_mm - c.cv_rmse_mm
            se = max(base.cv_se_mm, c.cv_se_mm)
            rows.append([pair[1], pair[0], f"{base.cv_rmse_mm:.4f} → {c.cv_rmse_mm:.4f}", f"{gain:+.4f}",
                         _num(gain / se, 3) if se > 0 else "–", str(c.parameters - base.parameters)])
        out["contributions"] = Table(["part added", "to", "CV RMSE / mm", "taken off / mm",
                                       "in standard errors", "parameters added"], rows, align="ll")
        out["reason"], out["rule"] = sel.reason, f"{sel.rule} rule, {sel.folds} folds of {sel.poses} calibration poses"
    if cal.residual is not None:
        r = cal.residual
        out["residual"] = Table(["item", "value"], [
            ["kernel", f"{r.kernel} over the joint angles (Gaussian process), shared by x, y, z"],
            ["predicts", "a translation of the tool, robot base frame (solver.residual)"],
            ["training poses", str(len(r.inputs_deg))],
            ["effective parameters", _num(r.effective_parameters, 4)],
            ["signal amplitude (1σ)", f"{np.sqrt(r.amplitude_mm2) * 1e3:.1f} µm"],
            ["noise (1σ per axis)", f"{np.sqrt(r.noise_mm2) * 1e3:.1f} µm"],
            ["length scales", ", ".join(f"q{i + 1} {v:.3g}°" for i, v in enumerate(r.length_scales_deg))]],
            align="ll")
    blocks: list[Any] = []
    if out["selection"] is not None:
        blocks += [Text.of("Chosen by ", Code("--model auto"), f" ({out['rule']}; the held-out configurations are in "
                           f"no fold): {out['reason']}."),
                   Heading("Cross-validation"), out["selection"], Heading("What each part contributes"),
                   out["contributions"]]
    else:
        blocks.append(Text.of("The model asked for; no cross-validation (", Code("--model auto"), " runs one)."))
    if out["residual"] is not None:
        blocks += [Heading("Residual part"), out["residual"]]
    return Section("model", f"Model: {name}", tuple(blocks), nav="Model")


def _held_out_coverage(cal: CalibrationFile, model: RobotModel, test: Measurements, scored: Measurements) -> str:
    """How often the held-out errors per axis (the whole model's: ``scored`` has the residual's
    correction taken off) fall within 1 and 2 of ``cell predict``'s sigma_mm; "" for a file
    without the uncertainty block."""
    sigma = cal.reading_sigma_mm(test)
    if sigma is None:
        return ""
    return coverage(scored.xyz - point_positions(model, scored.q, scored.smr, scored.approach), sigma).line()


def _write_page(out: Path, nominal: RobotModel, start: RobotModel, data: Measurements, held: np.ndarray,
                cal: CalibrationFile, rows: list[ParameterRow], facts: CampaignFacts | None,
                table: ComparisonTable | None, compare_error: str, identity: Section | None) -> Document:
    """Draw the figures into ``out`` and build the page's document (``solver.document``)."""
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
    # with a residual part, "after" is the whole model: its translation taken off the readings
    # scores model + residual exactly (solver.residual.corrected_readings)
    residual = cal.residual_model()
    scored = data if residual is None else corrected_readings(model, residual, data)
    e_before, e_after = pose_errors(start, data), pose_errors(model, scored)
    complete_index = np.array([index_of[int(p)] for p in e_after.complete_pose_ids], dtype=int)
    fit_complete = ~np.isin(e_after.complete_pose_ids, held)
    before, after = _Set(e_before, fit_rows, fit_complete), _Set(e_after, fit_rows, fit_complete)
    m_before, m_after = evaluate(start, fit), evaluate(model, scored.select(fit_rows))
    m_test = (evaluate(start, test), evaluate(model, scored.select(~fit_rows))) if len(test) else None

    figures: list[Figure] = []
    style: dict[Any, Any] = dict(STYLE)         # matplotlib types its keys as a Literal of every rc name
    with matplotlib.rc_context(style):
        _plot_position(out, data, n_smrs, before, after, cal.method, held_index, pose_index, len(order), figures)
        if n_smrs == 3 and complete_index.size:
            _plot_orientation(out, before, after, cal.method, complete_index, held_index, len(order), figures)
        if table is not None:
            plot_comparison(table, str(out / "compare.png"), dpi=DPI)
            figures.append(figure_file(None, out / "compare.png", "F_i, the sum of squared errors of each SMR, "
                                       "under every condition (Mao et al. Fig. 5)."))
            _plot_conditions(out, table, start, fit, n_smrs, figures)
        if facts is not None and facts.prediction is not None and facts.prediction.error_mm.size:
            _plot_prediction(out, facts.prediction, facts.search_radius_mm, figures)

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
    accuracy = [("before (nominal), fit", m_before), (f"after ({cal.method}), fit", m_after)]
    if m_test:
        accuracy += [("before (nominal), held out", m_test[0]), (f"after ({cal.method}), held out", m_test[1])]
    shown = {f.name: f for f in figures}

    def show(*names: str) -> list[Figure]:
        return [shown[n] for n in names if n in shown]

    def tables(pairs: list[tuple[str, Table]]) -> list[Heading | Table]:
        return [x for heading, t in pairs for x in (Heading(heading), t)]

    campaign = facts.campaign if facts else (cal.path.parent.name if cal.path else "")
    plural = "s" if n_smrs > 1 else ""
    sections = [] if identity is None else [identity]
    sections.append(Section("summary", "Summary", (
        Cards(tuple(cards)),
        Text.of("Before: the nominal kinematics with base and SMRs registered to the readings (the solver's start). "
                "After: the calibrated model. Fit: the configurations the calibration used.", note=True),
        *tables(_accuracy_tables(accuracy, n_smrs)))))
    sections.append(Section("positioning", "Positioning accuracy (Figs. 2–3 a, b)",
                            tuple(show("position_box.png", "position_map.png")), nav="Positioning"))
    orientation = show(*ORIENTATION_FIGURES)
    sections.append(Section("orientation", "Orientation accuracy (Figs. 2–3 c, d and Fig. 4)", tuple(orientation) or (
        Text.of(f"Orientation needs all three SMRs of a configuration; this robot has {n_smrs} SMR{plural}"
                + (" or no configuration had all three." if n_smrs == 3 else ".")),), nav="Orientation"))
    if m_test:
        heldout: tuple[Any, ...] = (
            Text.of(f"{m_test[1].n_poses} configurations ({', '.join(str(int(p)) for p in held)}) were kept out of the "
                    "fit: their errors say how the model does where it was not fitted."),
            *tables(_accuracy_tables([("before (nominal)", m_test[0]), (f"after ({cal.method})", m_test[1])], n_smrs)))
        covered = _held_out_coverage(cal, model, test, scored.select(~fit_rows))
        if covered:
            heldout += (Text.of("Held-out errors per axis against the predicted 1σ (", Code("cell predict"), "'s ",
                                Code("sigma_mm"), f": the parameters' uncertainty and a reading's scatter): {covered}."),)
    else:
        heldout = (Text.of("None: no configuration was held out (the plan's ", Code("holdout:"), " is empty or none of "
                           "its configurations was measured), so every error on this page is the fit's own and "
                           "flatters the model."),)
    sections.append(Section("heldout", "Held-out configurations", heldout, nav="Held-out"))
    sections.append(Section("comparison", "Methods compared (Table 3, Figs. 5–6)",
                            _comparison_blocks(table, cal.method, compare_error, bool(m_test), show),
                            nav="Methods compared"))
    sections.append(_model_section(cal))
    parameters, base = _parameter_tables(rows, model.base)
    identified = sum(r.status == "identified" for r in rows)
    sections.append(Section("parameters", "Parameters", (
        Text.of(f"{identified} of {len(rows)} candidate parameters identified; the other {len(rows) - identified} are "
                "linearly dependent on them at this data set and were held at their start values (the reason names "
                "the combination): nominal, or for an SMR coordinate its registered location. Lengths in mm, angles "
                "in degrees; 1-sigma from σ̂²(JᵀJ)⁻¹ at the solution. Joint and SMR rows compare with the robot file. "
                "The base has no nominal value (the robot file's base is only a guess): its rows give the step from "
                "the base registered with the nominal kinematics to the calibrated one, B = B₀·[Exp(r) | t] (t in mm, "
                "r in degrees about the robot's base axes) — the coordinates its 1-sigma refers to."),
        parameters, Heading("Calibrated base frame (tracker ← robot base)"), base)))
    sections.append(Section("campaign", "Campaign", _campaign_blocks(facts, data, n_smrs, show)))
    solver, constraints = _solver_tables(cal)
    sections.append(Section("solver", "Solver", (solver, *((Heading("Distance-invariance constraints (eqs. 8–9)"),
                                                             constraints) if constraints else ()))))
    own = [("index.html", None, "this page"), ("report.pdf", None, "this page as PDF, for print and the archive"),
           *((f.name, (out / f.name).stat().st_size, f"Figure {n}") for n, f in enumerate(figures, 1))]
    sections.append(Section("files", "Files", (
        Text.of("Every file of the campaign directory as this report found it (sizes in bytes); the report's own "
                "files are in ", Code("report/"), "."),
        folder_files(out.parent, "report", FILES, own))))
    return Document(f"Calibration report — {nominal.name}", Text.of(
        f"campaign {campaign} · method ", Strong(cal.method), f" · {len(ids)} configurations with readings, "
        f"{len(held)} held out · {len(data)} SMR readings · {n_smrs} SMR{plural}"), tuple(sections),
        date_ns=facts.ended_ns if facts else None)


def _comparison_blocks(table: ComparisonTable | None, method: str, compare_error: str, has_held: bool,
                       show) -> tuple[Any, ...]:
    if table is None:
        return (Text.of(f"No comparison: {compare_error}"),)
    comparison, mine = _comparison_table(table, method)
    blocks: list[Any] = [
        Text.of("Every condition of the paper fitted to these readings: 0 nominal, 1–3 one SMR each, 4 the sum of "
                "squares, 5 minimax (max F_i, this paper), 6 pose errors; each with loss "
                f"{table.loss} and model {table.model}, as the solve wrote them (comparison.yaml). F_i, RMSE(φ) and "
                "orientation on the fit's readings" + ("; held-out rows on the held-out configurations" if has_held else "")
                + "."),
        *((Text.of(Strong(table.note)),) if table.note else ()),
        comparison]
    if mine:
        blocks.append(Text.of(f"Bold: the best calibrated value of each row. This campaign's result is condition {mine}.",
                              note=True))
    return (*blocks, *show("compare.png", "conditions_box.png"))


def _campaign_blocks(facts: CampaignFacts | None, data: Measurements, n_smrs: int, show) -> tuple[Any, ...]:
    if facts is None:
        return (Text.of("No campaign record: these readings did not come from a campaign."),)
    t = _facts_tables(facts, data, n_smrs)
    blocks: list[Any] = [t["facts"], Heading("Skipped configurations"),
                         t["skipped_poses"] or Text.of("None: every configuration gave at least one reading."),
                         Heading("SMRs given up on"),
                         t["skipped_smrs"] or Text.of("None: every SMR was read where it was asked for.")]
    if t["damaged"]:
        blocks += [Heading("Damaged records"),
                   Text.of("These records failed their integrity check: they were left out of measurements.csv and "
                           "measured again."), t["damaged"]]
    if facts.prediction is not None and facts.prediction.error_mm.size:
        blocks += [Heading("Prediction error of the tracker search"),
                   _prediction_table(facts.prediction, facts.search_radius_mm), *show("prediction.png")]
    return tuple(blocks)
