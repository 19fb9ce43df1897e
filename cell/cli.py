"""The ``cell`` command line (docs/design.md, CLI). Exit codes: ``cell.exits.ExitCode``, the one
table. No option may be abbreviated (``--time-scal`` is an error, not ``--time-scale``).

Module level imports only what every command needs (argparse, rich, the choice names of
``solver.methods``): ``cell --help`` and ``cell ctl`` must answer without loading numpy, scipy or
the solver, so each command imports its own machinery.
"""
from __future__ import annotations

import argparse
import errno
import gc
import logging
import os
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, NoReturn, Sequence, cast

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from cell.exits import ExitCode, summary as exit_summary
from cell.states import CampaignState
from solver.errors import InputError
from solver.methods import DEFAULT_LOSS, DEFAULT_METHOD, DEFAULT_MODEL, LOSSES, METHODS, MODEL_PARTS, QP_SOLVER_NAMES, canonical_model

if TYPE_CHECKING:
    from solver.calibrate import CalibrationResult
    from solver.measurements import Measurements
    from solver.model import RobotModel


DEMO_PLAN = Path("plans/irb2600.yaml")        # the README's demo plan: `cell check`'s default
EPILOG = f"exit codes: {exit_summary()} (docs/design.md, CLI: what each means)"
class Parser(argparse.ArgumentParser):
    """Every parser of the command line, sub-commands included: no abbreviated options (a
    `--time-scal 0.05` that argparse took for `--time-scale` once ran a full-speed campaign)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)


class _Skipped:
    """The stand-in for the sub-command parsers a run does not need: everything added to it is
    dropped (argparse's parsers and arguments cost ~10 ms over all the commands, about what the
    solver takes on 100 poses)."""

    def __getattr__(self, name: str) -> Callable[..., "_Skipped"]:
        return lambda *args, **kwargs: self


SKIPPED = _Skipped()


def _parser(only: str | None = None) -> argparse.ArgumentParser:
    """The command line's parser: every sub-command, or with ``only`` that one alone (``main``:
    the command named first, whose parser, usage and errors are the same either way)."""
    p = Parser(prog="cell", description="kincell: robot calibration measurement cell", epilog=EPILOG)
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)

    def add(name: str, **kwargs: Any) -> argparse.ArgumentParser:
        if only in (None, name):
            return sub.add_parser(name, **kwargs)
        sub.choices[name] = cast(Parser, SKIPPED)      # named in the usage line all the same
        return cast(argparse.ArgumentParser, SKIPPED)

    def data_source(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("dir", nargs="?", type=Path,
                        help="campaign or data directory (measurements.csv + robot.yaml)")
        sp.add_argument("--measurements", type=Path, help="measurements CSV")
        sp.add_argument("--robot", type=Path, help="robot model YAML")
        sp.add_argument("--holdout", type=int, metavar="K",
                        help="keep K poses spread over the data out of the fit, for validation "
                             "(default: a campaign's plan's held-out configurations, else 0)")

    s = add("solve", help="calibrate a robot from SMR measurements")
    data_source(s)
    s.add_argument("--method", choices=METHODS,
                   help=f"calibration method (default: a campaign's own, from its run.yaml; else {DEFAULT_METHOD})")
    s.add_argument("--qp", choices=sorted(QP_SOLVER_NAMES), default="osqp",
                   help="QP solver of the minimax SQP (default osqp)")
    s.add_argument("--model", type=_model, help=MODEL_HELP + " (default: a campaign's own; else geometric)")
    s.add_argument("--loss", choices=LOSSES,
                   help=f"outlier (least squares, far-off readings down-weighted and listed), linear (plain least "
                        f"squares: turns that off), huber, cauchy (default: a campaign's own; else {DEFAULT_LOSS})")
    s.add_argument("--out", type=Path, help="calibration.yaml to write (default: next to the data)")
    s.add_argument("--urdf", type=Path, help="also write the calibrated robot as URDF (metres)")

    c = add("compare", help="the paper's Table 3: every method on the same data")
    data_source(c)
    c.add_argument("--out", type=Path, help="folder for compare.csv / compare.md / compare.png")

    rp = add("report", help="(re)write a campaign's report/ and its exports (URDF, parameters.csv)")
    rp.add_argument("dir", type=Path, help="a solved campaign directory")

    pr = add("predict", help="the model's SMR positions for the poses of a measurements CSV")
    pr.add_argument("calibration", type=Path)
    pr.add_argument("--measurements", type=Path, required=True)
    pr.add_argument("--out", type=Path, help="CSV to write (default: standard output)")

    run = add("run", help="run a campaign: measure every configuration of PLAN, then solve",
                         epilog="the options are stored in the campaign (run.yaml, cell.yaml); "
                                "`cell resume DIR` continues with them")
    run.add_argument("plan", type=Path)
    run.add_argument("--campaign", type=Path, help="campaign directory to create (default campaigns/<plan>-<time>)")
    _run_options(run)
    _solve_options(run)
    run.add_argument("--no-solve", action="store_true", default=None, help="measure only")
    run.add_argument("--live", metavar="[HOST:]PORT", help="serve a live Foxglove view at [HOST:]PORT (a bare port: 127.0.0.1; docs/live.md)")
    run.add_argument("--dry-run", action="store_true",
                     help="move through the plan's configurations in order at reduced speed without measuring "
                          "(no campaign is created), so an operator sees the clearance first; Ctrl-C stops the robot")
    run.add_argument("--speed-scale", type=float, metavar="S",
                     help="--dry-run: fraction of the configured speed, 0 < S <= 1 (default 0.25; docs/drivers.md)")

    ck = add("check", help="preflight: talk to every configured device without moving it, one table; "
                                      "exit 0 when the cell can run")
    ck.add_argument("--config", type=Path, help="cell config (default: the embedded simulated cell)")
    ck.add_argument("--plan", type=Path, help=f"the plan whose joint limits the arm and its first configuration must "
                                              f"be inside (default {DEMO_PLAN}, the README's)")
    ck.add_argument("--json", action="store_true", help="print the check as JSON instead of the table")
    ck.add_argument("--timeout", type=float, default=30.0,
                    help="seconds the whole check may take (default 30; each driver has its own connection timeouts)")

    sd = add("simulate-device", help="serve a device's wire protocol on loopback with a simulated arm or "
                                                "tracker behind it, for your own tools (until Ctrl-C / SIGTERM)")
    sd.add_argument("name", help="the simulated device: abb, ur, emscon")
    sd.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; anything beyond "
                                                         "loopback only when given, with a warning)")
    sd.add_argument("--port", type=int, help="(first) port to listen on (default: the simulator's, or a free one)")
    sd.add_argument("--robot", type=Path, help="robot model YAML (default plans/robots/<the simulator's robot>.yaml)")
    sd.add_argument("--seed", type=int, default=0, help="simulated world seed (default 0)")
    sd.add_argument("--config", type=Path, help="YAML of the simulator's options (fault injection, identity)")
    sd.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="one simulator option (a YAML value), over --config's; repeatable")

    res = add("resume", help="continue a campaign from its MCAP record, with its stored options",
                         epilog="options default to the campaign's stored ones; a different value is refused "
                                "(exit 2), except --time-scale")
    res.add_argument("dir", type=Path)
    _run_options(res, with_config=True)
    _solve_options(res)
    res.add_argument("--no-solve", action="store_true", default=None)
    res.add_argument("--live", metavar="[HOST:]PORT", help="serve a live Foxglove view at [HOST:]PORT (a bare port: 127.0.0.1; docs/live.md)")

    rec = add("record", help="run the recorder as its own process")
    rec.add_argument("--config", type=Path)

    mc = add("mcap", help="MCAP segment tools")
    mc_sub = mc.add_subparsers(dest="mcap_command", required=True, parser_class=Parser)
    mc_rec = mc_sub.add_parser("recover", help="rewrite a cut or damaged segment as a complete file of its verified records")
    mc_rec.add_argument("file", type=Path)

    pl = add("plan", help="plan a campaign for a robot")
    pl.add_argument("robot", type=Path)
    pl.add_argument("--n", type=int, default=100, help="configurations")
    pl.add_argument("--out", type=Path, required=True)
    pl.add_argument("--holdout", type=int, default=10, help="configurations reserved for validation")
    pl.add_argument("--tracker-at", type=float, nargs=3, default=(3000.0, 0.0, 700.0), metavar=("X", "Y", "Z"),
                    help="tracker position in the robot base frame, mm (it faces the robot)")
    pl.add_argument("--seed", type=int, default=0)
    pl.add_argument("--candidates", type=int, default=5000, help="feasible candidate pool the plan is chosen from")
    pl.add_argument("--restarts", type=int, default=2, help="random starts of the D-optimal exchange")
    pl.add_argument("--dwell", type=float, default=10.0, help="settling time per configuration, s")
    pl.add_argument("--iso9283", action="store_true", help="an ISO 9283 pose test instead: P1-P5 of the cube, "
                    "30 cycles, one approach direction (docs/iso9283.md)")
    pl.add_argument("--cube", type=float, metavar="SIZE", help="--iso9283: the cube's edge, mm (default: 80%% of the "
                    "largest that fits)")
    pl.add_argument("--speed", type=float, default=100.0, help="--iso9283: the test speed, %% of rated (recorded)")
    pl.add_argument("--load", type=float, default=0.0, help="--iso9283: the load carried, kg (recorded)")
    pl.add_argument("--directions", type=int, choices=(1, 3), default=1, help="--iso9283: approach directions per "
                    "pose; 3 adds the multi-directional test (vAP)")
    pl.add_argument("--calibration", type=Path, help="--iso9283: compensate the joints with this calibration.yaml "
                    "(the same cube and poses, for `cell iso9283 --before`)")

    iso = add("iso9283", help="ISO 9283 pose accuracy and repeatability of a measured --iso9283 campaign")
    iso.add_argument("dir", type=Path, help="the campaign directory")
    iso.add_argument("--before", type=Path, metavar="DIR", help="the same test run before (uncompensated), side by side")
    iso.add_argument("--json", action="store_true", help="print the result as JSON")
    iso.add_argument("--report", action="store_true", help="also write DIR/iso9283/ (index.html, scatter.png, iso9283.json)")

    dm = add("daemon", help="run the cell as a service commanded over Zenoh (cell ctl)")
    dm.add_argument("--config", type=Path)
    dm.add_argument("--live", metavar="[HOST:]PORT",
                    help="serve a live Foxglove view at [HOST:]PORT (default: the config's live.listen; "
                         "docs/live.md)")

    ctl = add("ctl", help="command a running daemon; `ctl status` shows its campaign, "
                         "`ctl watch` follows it to its end (and exits as `cell run` would)")
    if ctl is not SKIPPED:          # the daemon's commands: the bus's messages, loaded for `cell ctl` only
        from cell.record.messages import COMMANDS as CTL_ACTIONS
        ctl.add_argument("action", choices=(*CTL_ACTIONS, "watch"))
    ctl.add_argument("plan", nargs="?", help="for start: the plan's name in the daemon's plan directory")
    ctl.add_argument("--cell", help="cell id (default: the config's)")
    ctl.add_argument("--config", type=Path, help="cell config with the bus endpoint and credentials")
    ctl.add_argument("--campaign", help="campaign name under the daemon's campaign root (start: to create; "
                                        "resume: to continue)")
    ctl.add_argument("--dwell", type=float)
    ctl.add_argument("--time-scale", type=float)
    ctl.add_argument("--seed", type=int)
    _solve_options(ctl)
    ctl.add_argument("--no-solve", action="store_true")
    ctl.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the daemon")
    ctl.add_argument("--json", action="store_true", help="status: the daemon's reply as JSON (the machine form)")
    ctl.add_argument("--interval", type=float, default=0.5, help="watch: seconds between polls of the daemon")

    sim = add("simulate", help="write a simulated data set with its true robot")
    sim.add_argument("robot", type=Path, help="nominal robot model YAML")
    sim.add_argument("--out", type=Path, required=True, help="folder for measurements.csv, robot.yaml, truth.yaml")
    sim.add_argument("--poses", type=int, default=100)
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--compliance", action="store_true", help="add gravity-induced joint deflection")
    sim.add_argument("--mislock-rate", type=float, default=0.0,
                     help="fraction of readings locked on a wrong return (mm-size gross errors)")

    cp = add("compensate", help="corrected joint targets that make the calibrated robot reach "
                                           "what nominal targets or Cartesian poses mean")
    cp.add_argument("calibration", type=Path, help="calibration.yaml")
    what = cp.add_mutually_exclusive_group(required=True)
    what.add_argument("--joints", type=Path, help="CSV id?,q1..qN: joint targets for the nominal model (deg)")
    what.add_argument("--poses", type=Path, help="CSV id?,x,y,z,rx,ry,rz,q1..qN: flange poses in the base "
                                                 "frame (mm, fixed-axis XYZ deg) with the controller's IK joints")
    what.add_argument("--program", type=Path, help="robot program whose targets to compensate: ABB RAPID "
                                                   "(.mod/.modx/.prg), KUKA KRL (.src and its .dat), URScript "
                                                   "(.script) or Fanuc LS (.ls); docs/compensation.md")
    cp.add_argument("--out", type=Path, required=True, help="CSV of corrected joint targets (or, with --program, "
                                                            "the compensated program) to write")
    cp.add_argument("--json", action="store_true", help="with --program: print the summary as one JSON object")
    cp.add_argument("--frames", type=Path, help="with --program: the controller's numbered frames the program names "
                                                "(KRL: its $config.dat; Fanuc: a YAML of UF/UT frames)")
    cp.add_argument("--nominal", type=Path, help="nominal robot model the controller uses "
                                                 "(default: robot.yaml beside the calibration)")

    rt = add("router", help="run a Zenoh router that many cells join (docs/fleet.md)")
    rt.add_argument("--config", type=Path, help="ROUTER.yaml: listen, connect, users_file, tls, acl")
    ar = add("archive", help="keep a second copy of every campaign of every cell on the router")
    ar.add_argument("--root", type=Path, required=True, help="directory of the copies: ROOT/<cell>/<campaign>/")
    ar.add_argument("--config", type=Path, help="config whose bus section joins the router (an observer)")
    ar.add_argument("--solve", action="store_true",
                    help="solve and report here the finished campaigns a cell did not solve")
    ar.add_argument("--campaign-mb", type=float, default=256.0,
                    help="disk one campaign's copy may take (MiB; a 100-configuration campaign is ~1)")
    ar.add_argument("--cell-gb", type=float, default=64.0, help="disk one cell's copies may take (GiB)")
    ar.add_argument("--cell-budget-s", type=float, default=5.0,
                    help="time one cell may take of each pass (s), so one slow cell cannot stall the others")
    fl = add("fleet", help="every cell on the router: status, recalibration after maintenance")
    fl_sub = fl.add_subparsers(dest="fleet_command", required=True, parser_class=Parser)
    fs = fl_sub.add_parser("status", help="one table of every cell seen on the router")
    fs.add_argument("--config", type=Path, help="config whose bus section joins the router")
    fs.add_argument("--json", action="store_true")
    fs.add_argument("--recalibrations", type=Path, default=Path("fleet-recalibration"),
                    help="where `cell fleet recalibrate --out` wrote its verdicts (the newer of those and "
                         "the cell's own is shown)")
    fb = fl_sub.add_parser("lab", help="write a loopback fleet (router, cells, clients, credentials) into DIR")
    fb.add_argument("dir", type=Path, help="a new or empty directory")
    fb.add_argument("--cells", default="cell1,cell2", help="the cells' names (default: cell1,cell2)")
    fb.add_argument("--port", type=int, default=7447, help="the router's port on 127.0.0.1 (default: 7447)")
    fb.add_argument("--plans", type=Path, default=Path("plans"), help="the daemons' plan directory (default: plans)")
    fr = fl_sub.add_parser("recalibrate", help="scripted recalibration on several cells at once")
    fr.add_argument("--config", type=Path, help="config whose bus section joins the router (an operator)")
    fr.add_argument("--cells", required=True, help="A,B,...: the cells to recalibrate")
    fr.add_argument("--plan", required=True, help="the plan's name in each daemon's plan directory")
    fr.add_argument("--baselines", type=Path, required=True, help="directory of <cell>.yaml baselines")
    fr.add_argument("--out", type=Path, default=Path("fleet-recalibration"),
                    help="where each cell's fetched campaign and recalibration.yaml go")
    fr.add_argument("--tolerance-mm", type=float, default=0.1)
    fr.add_argument("--timeout", type=float, default=3600.0, help="seconds to wait for the cells")
    fr.add_argument("--json", action="store_true", help="print the aggregated result as JSON")

    rc = add("recalibrate", help="after maintenance: measure PLAN, check the baseline, re-identify")
    rc.add_argument("--plan", type=Path, required=True)
    rc.add_argument("--baseline", type=Path, required=True, help="the calibration.yaml in service")
    rc.add_argument("--campaign", type=Path, help="campaign directory to create (default campaigns/<plan>-<time>)")
    rc.add_argument("--tolerance-mm", type=float, default=0.1,
                    help="the baseline holds while its RMSE on the new readings is within this (default 0.1)")
    _run_options(rc)
    rc.add_argument("--json", action="store_true", help="print one JSON summary object on standard output")
    return p


def usage_text() -> str:
    """Every command's usage line (``cell <command> --help``'s, without ``usage:`` and ``[-h]``),
    unwrapped: docs/design.md's CLI block is this text (``tools/cli_usage.py`` writes it)."""
    lines = []

    def walk(parser: argparse.ArgumentParser) -> None:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            formatter = argparse.HelpFormatter(parser.prog, width=100_000)
            formatter.add_usage(parser.usage, parser._actions, parser._mutually_exclusive_groups, prefix="")
            lines.append(formatter.format_help().strip().replace(" [-h]", "", 1))
            return
        for child in dict.fromkeys(subs[0].choices.values()):      # each once (no aliases here)
            walk(child)
    walk(_parser())
    return "\n".join(lines) + "\n"


def _run_options(p: argparse.ArgumentParser, with_config: bool = True) -> None:
    if with_config:
        p.add_argument("--config", type=Path, help="cell config (default: the embedded simulated cell)")
    p.add_argument("--dwell", type=float, help="settling time per configuration, s (default: the plan's)")
    p.add_argument("--time-scale", type=float, help="simulated clock: 1 real time, 0 no waiting")
    p.add_argument("--seed", type=int, help="simulated world and noise seed (default: the config's)")


MODEL_HELP = (f"geometric (the kinematic parameters), or it plus parts joined by '+': "
              f"{', '.join(MODEL_PARTS)} (gravity deflection, the first harmonic of each joint's error, "
              "its first two, backlash, a smooth correction over the joints), e.g. compliance+periodic; or auto (k-fold cross-validation "
              "on the calibration poses picks)")


def _model(text: str) -> str:
    """``--model``: a combination of model parts, checked and spelt canonically (argparse turns
    the error into a usage message and exit code 2)."""
    try:
        return canonical_model(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _solve_options(p: argparse.ArgumentParser) -> None:
    """The solver's choices a campaign stores (no default here: a new campaign takes the
    solver's, a resumed one its own)."""
    p.add_argument("--method", choices=METHODS, help="calibration method at the end (default minimax)")
    p.add_argument("--model", type=_model, help=MODEL_HELP + " (default geometric)")
    p.add_argument("--loss", choices=LOSSES, help=f"{', '.join(LOSSES)} (default {DEFAULT_LOSS})")


def _load_data(args: argparse.Namespace) -> tuple[RobotModel, Measurements, Path, int]:
    """Robot and readings from a data directory or --measurements/--robot (a campaign directory
    goes through ``cell.reporting``); returns the folder outputs go to and --holdout K."""
    from solver.measurements import read_measurements
    from solver.robotfile import load_robot
    if args.dir is not None:
        if args.measurements or args.robot:
            raise InputError(None, "give either a directory or --measurements with --robot, not both")
        if not args.dir.is_dir():
            raise InputError(args.dir, "no such directory")
        robot_path, csv_path = args.dir / "robot.yaml", args.dir / "measurements.csv"
        out_dir = args.dir
    else:
        if not (args.measurements and args.robot):
            raise InputError(None, "give a directory, or both --measurements CSV and --robot ROBOT.yaml")
        robot_path, csv_path = args.robot, args.measurements
        out_dir = args.measurements.parent
    robot = load_robot(robot_path)
    data = read_measurements(csv_path, robot)
    n_poses = len(data.pose_ids())
    holdout = 0 if args.holdout is None else args.holdout
    if holdout < 0 or holdout >= n_poses:
        raise InputError(csv_path, f"--holdout {holdout}: must be 0 to {n_poses - 1} for {n_poses} poses")
    # fewer coordinates than parameters cannot calibrate anything (and hides behind "converged")
    fit_readings = len(data) * (n_poses - holdout) / n_poses
    if 3 * fit_readings <= len(robot.parameter_names()):
        raise InputError(csv_path, f"{n_poses - holdout} poses to fit ({int(fit_readings)} readings) are too few "
                                   f"for the {len(robot.parameter_names())} parameters of {robot.name}")
    return robot, data, out_dir, holdout


def _summary(result: CalibrationResult, data: Measurements, out: Path, console: Console) -> None:
    from solver.selection import inferred_approach_warning
    table = Table(title=f"{result.model.name}: method {result.method}")
    table.add_column("data set")
    for col in ("poses", "RMSE mm", "max mm", "RMSE(phi) mm", "orient RMS mrad"):
        table.add_column(col, justify="right")
    for name, m in result.metrics.items():
        orient = "–" if m.orient_rms_rad is None else f"{m.orient_rms_rad * 1e3:.3f}"
        table.add_row(name, str(m.n_poses), f"{m.rmse_mm:.4f}", f"{m.max_mm:.4f}", f"{m.rmse_phi_mm:.4f}", orient)
    console.print(table)
    warning = inferred_approach_warning(result.model_name, data)
    if warning:
        console.print(f"[yellow]warning:[/yellow] {escape(warning)}", soft_wrap=True)
    robust, minimax = result.solver.robust, result.solver.minimax
    if robust is not None:
        console.print(f"{robust.loss} loss: {len(robust.downweighted)} reading(s) down-weighted "
                      f"(robust sigma {robust.robust_sigma_mm * 1e3:.1f} um)", soft_wrap=True)
    if minimax is not None:
        console.print(f"minimax: active SMRs {minimax.active_set}, KKT residual {minimax.kkt_residual:.2e} "
                      f"({minimax.sqp_iterations} SQP iterations, {minimax.qp_solver})", soft_wrap=True)
    if result.selection is not None:
        sel = result.selection
        cv = Table(title=f"--model auto: {sel.folds}-fold cross-validation on {sel.n_poses} calibration poses")
        for col in ("model", "CV RMSE mm", "spread mm", "params", "effective", "time s"):
            cv.add_column(col, justify="left" if col == "model" else "right")
        for c in sel.candidates:
            cv.add_row(("* " if c.model == sel.chosen else "") + c.model, f"{c.mean_mm:.4f}", f"{c.std_mm:.4f}",
                       str(c.n_parameters), f"{c.effective_parameters:.1f}", f"{c.time_s:.2f}")
        console.print(cv)
        console.print(f"chose {sel.chosen} ({sel.rule} rule): {sel.reason}", soft_wrap=True)
    if result.residual is not None:
        h = result.residual.hyper
        console.print(f"residual: {result.residual.inputs_rad.shape[0]} training poses, "
                      f"{result.residual.effective_parameters:.1f} effective parameters, "
                      f"noise {h.noise_mm2 ** 0.5 * 1e3:.1f} um, amplitude {h.amplitude_mm2 ** 0.5 * 1e3:.1f} um",
                      soft_wrap=True)
    console.print(f"{len(result.identified)} parameters identified, {len(result.fixed)} held "
                  f"(cond {result.condition_number:.3g}); solver {result.solver.time_s * 1e3:.0f} ms, "
                  f"{result.solver.iterations} iterations, converged={result.solver.converged}")
    console.print(f"wrote {out}", soft_wrap=True)


def cmd_solve(args: argparse.Namespace, console: Console) -> int:
    from solver.result import write_result
    from solver.selection import solve
    if _is_campaign(args):
        return _solve_campaign(args, console)
    robot, data, out_dir, holdout = _load_data(args)
    method, loss, model = args.method or DEFAULT_METHOD, args.loss or DEFAULT_LOSS, args.model or DEFAULT_MODEL
    with _fit_progress(console, model) as on_step:
        result = solve(robot, data, method, holdout=holdout, qp=args.qp, loss=loss, model=model, on_step=on_step)
    out = args.out or out_dir / "calibration.yaml"
    write_result(result, out)
    _write_urdf(args, result, console)
    _summary(result, data, out, console)
    return 0


def _is_campaign(args: argparse.Namespace) -> bool:
    return args.dir is not None and not (args.measurements or args.robot) and (args.dir / "plan.yaml").exists()


def _solve_campaign(args: argparse.Namespace, console: Console) -> int:
    """A campaign's solve (``cell.reporting.solve_campaign``): its checked readings, its own
    options unless named, said on the first line."""
    from cell.intent import load_options
    from cell.reporting import campaign_options, solve_campaign
    options = campaign_options(load_options(args.dir), args.method, args.loss, args.model)
    console.print(f"solving with {options.said}", soft_wrap=True)
    with _fit_progress(console, options.model) as on_step:
        solved = solve_campaign(args.dir, args.method, args.loss, args.model, qp=args.qp, on_step=on_step,
                                out=args.out, holdout_count=args.holdout)
    _write_urdf(args, solved.result, console)
    _summary(solved.result, solved.campaign.data, solved.calibration, console)
    console.print(f"wrote {solved.comparison}" if solved.comparison else solved.note, soft_wrap=True)
    return 0


@contextmanager
def _fit_progress(console: Console, model: str) -> Iterator[Any]:
    """A progress bar over the fits of ``--model auto`` or a ``+residual`` model (None otherwise)."""
    if model != "auto" and "+" not in model:
        yield None
        return
    from rich.progress import Progress
    from solver.selection import steps
    with Progress(console=console, transient=True) as progress:
        task = progress.add_task(f"model {model}", total=steps(model))

        def on_step(what: str) -> None:
            progress.update(task, description=what)
            progress.advance(task)
        yield on_step


def _write_urdf(args: argparse.Namespace, result: "CalibrationResult", console: Console) -> None:
    if args.urdf:
        from solver.urdf import write_urdf
        write_urdf(result.model, args.urdf)
        console.print(f"wrote {args.urdf}", soft_wrap=True)


def cmd_compare(args: argparse.Namespace, console: Console) -> int:
    from rich.progress import Progress
    from solver.compare import compare, plot_comparison
    from solver.fileio import write_text_atomic
    campaign = None
    if _is_campaign(args):
        from cell.reporting import campaign_options, open_campaign
        campaign = open_campaign(args.dir)
        robot, data, out_dir = campaign.plan.robot, campaign.data, args.dir
        holdout: int | list[int] = campaign.holdout if args.holdout is None else args.holdout
        options = campaign_options(campaign.options)
        console.print(f"every method with {options.said}", soft_wrap=True)
    else:
        robot, data, out_dir, holdout = _load_data(args)
    out_dir = args.out or out_dir
    n_methods = 6 if robot.n_smrs == 3 else 1 + robot.n_smrs
    with Progress(console=console, transient=True) as progress:
        task = progress.add_task("fitting the conditions", total=n_methods)
        if campaign is not None:
            from cell.reporting import write_campaign_comparison
            table, note = write_campaign_comparison(campaign, options, on_condition=lambda m: progress.advance(task))
            if table is None:
                raise InputError(args.dir, note)
        else:
            table = compare(robot, data, holdout=holdout, on_condition=lambda m: progress.advance(task))
    shown = Table(title="Sum of squared errors per condition (Mao et al. 2019, Table 3)")
    shown.add_column("quantity", no_wrap=True)
    for col in table.columns:
        shown.add_column(col.replace(" ", "\n", 1), justify="right")
    for name, values in table.rows:
        shown.add_row(name, *("–" if v is None else f"{v:.4g}" for v in values))
    Console(width=max(Console().width, 100)).print(shown)
    if table.note:
        console.print(table.note, soft_wrap=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out_dir / "compare.csv", table.to_csv())
    markdown = table.to_markdown()
    if campaign is not None:                # what made the readings, ahead of the table (cell.identity)
        from cell.identity import read_identity
        from solver.document import render_markdown
        identity = read_identity(campaign.directory, campaign.segments, finishing=True)
        markdown = (f"# Methods compared on campaign {campaign.store.id}\n\n" + render_markdown([identity.section()])
                    + "## Sum of squared errors per condition (Mao et al. 2019, Table 3)\n\n" + markdown)
    write_text_atomic(out_dir / "compare.md", markdown)
    plot_comparison(table, str(out_dir / "compare.png"))
    console.print(f"wrote {out_dir / 'compare.csv'}, compare.md, compare.png"
                  + (", comparison.yaml (the report's)" if campaign is not None else ""), soft_wrap=True)
    return 0


def cmd_report(args: argparse.Namespace, console: Console) -> int:
    from cell.reporting import write_campaign_report
    files = write_campaign_report(args.dir)
    console.print(f"wrote {files.page} ({len(files.figures)} figures), {files.pdf}, "
                  + ", ".join(str(p) for p in files.exports.files), soft_wrap=True)
    if files.exports.ur_skipped:
        console.print(f"no ur_kinematics.yaml: {files.exports.ur_skipped}", soft_wrap=True)
    return 0


def cmd_predict(args: argparse.Namespace, console: Console) -> int:
    from solver.fileio import write_text_atomic
    from solver.measurements import measurements_csv, read_measurements
    from solver.calibfile import load_prediction
    from solver.residual import corrected_positions
    model, residual, calibration = load_prediction(args.calibration)
    data = read_measurements(args.measurements, model)
    # sigma_mm: 1-sigma per axis of a reading about the prediction (parameters, residual, noise),
    # what held-out errors scatter by; a file from before the uncertainty block: the residual's own
    sigma = None if calibration is None else calibration.reading_sigma_mm(data)
    if sigma is None and residual is not None:
        sigma = residual.predict(data.q)[1]
    extra = None if sigma is None else {"sigma_mm": sigma}
    text = measurements_csv(data, xyz=corrected_positions(model, residual, data.q, data.smr, data.approach), extra=extra)
    if args.out:
        write_text_atomic(args.out, text)
        console.print(f"wrote {args.out}", soft_wrap=True)
    else:
        sys.stdout.write(text)
    return 0


def cmd_simulate(args: argparse.Namespace, console: Console) -> int:
    from drivers.sim.world import TrackerNoise, make_world, write_dataset
    from solver.robotfile import load_robot
    if args.poses < 1:
        raise InputError(None, f"--poses {args.poses}: must be at least 1")
    robot = load_robot(args.robot)
    if not 0 <= args.mislock_rate < 1:
        raise InputError(None, f"--mislock-rate {args.mislock_rate}: must be in [0, 1)")
    world = make_world(robot, seed=args.seed, compliance=args.compliance,
                       noise=TrackerNoise(mislock_rate=args.mislock_rate))
    data, _ = world.dataset(args.poses, args.seed)
    write_dataset(world, data, args.out)
    console.print(f"wrote {args.out}/measurements.csv ({len(data)} readings, {args.poses} poses), "
                  f"robot.yaml (nominal) and truth.yaml", soft_wrap=True)
    return 0


def _campaign(args: argparse.Namespace, console: Console, resumed: bool) -> int:
    import signal
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
    from cell.config import load_config
    from cell.intent import RunRequest
    from cell.runner import RunHooks, resume_campaign, run_campaign, start_campaign
    # every input is checked before the campaign directory exists (or, resuming, is touched)
    request = RunRequest.of({"seed": args.seed, "dwell_s": args.dwell, "time_scale": args.time_scale,
                             "method": args.method, "model": args.model, "loss": args.loss,
                             "solve": False if args.no_solve else None})
    address = _live_option(args.live)
    live = None
    if resumed:
        store, config, options = resume_campaign(args.dir, request, config_path=args.config)
        try:
            live = _live_server(config.cell, address, config.live.origins)
        except BaseException:
            store.release()
            raise
        _print_damaged(console, store.record())
    else:
        config = load_config(args.config)
        live = _live_server(config.cell, address, config.live.origins)      # before the directory: a taken port creates nothing
        try:
            store = start_campaign(args.plan, args.campaign, config, request, args.config)
        except BaseException:
            if live is not None:
                live.close()
            raise
        options = None                              # the ones just stored
    sequencers: list = []
    stop_requested: list[int] = []

    def on_stop(signum, frame):      # SIGTERM or the first Ctrl-C: finish the reading in hand, exit 4
        if stop_requested and signum == signal.SIGINT:
            raise KeyboardInterrupt          # a second Ctrl-C: now
        stop_requested.append(signum)
        for s in sequencers:
            s.request_stop()

    def on_sequencer(sequencer) -> None:
        sequencers.append(sequencer)
        if stop_requested:                   # a signal before the sequencer existed still counts
            sequencer.request_stop()
    previous = {sig: signal.signal(sig, on_stop) for sig in (signal.SIGTERM, signal.SIGINT)}
    progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                        TextColumn("{task.fields[info]}"), TimeRemainingColumn(), console=console, transient=False)
    task = progress.add_task("configurations", total=None, info="")

    def on_start(sequencer, estimate_s):
        if live is not None:
            live.set_robot(sequencer.plan.robot)
            console.print(f"live view: ws://{live.address.host}:{live.port} (view-only)", soft_wrap=True)
        console.print(f"campaign {store.directory}: {len(sequencer.plan.ids)} configurations, "
                      f"estimated {estimate_s / 60:.0f} min at real timings", soft_wrap=True)
        progress.update(task, total=len(sequencer.plan.ids), completed=sequencer.stats.done)

    def on_progress(p):
        progress.update(task, completed=p.done, info=f"{p.measured} readings, {p.retries} retries, {p.skipped} skipped")

    tap = live is not None and config.recorder.in_process
    hooks = RunHooks(on_start=on_start, on_progress=on_progress, on_sequencer=on_sequencer,
                     on_record=live.feed if tap else None, on_bus=live.follow if live is not None and not tap else None)
    try:
        with progress:
            result = run_campaign(store, config, options, resumed=resumed, hooks=hooks)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        store.release()
        if live is not None:
            live.close()
    if result.state is CampaignState.FINISHED:
        console.print(f"finished in {result.wall_s:.1f} s: {store.directory / 'measurements.csv'}", soft_wrap=True)
        if result.calibration:
            console.print(f"calibration: {result.calibration}\nreport: {result.report}", soft_wrap=True)
    elif result.state is CampaignState.STOPPED:
        console.print(f"stopped; continue with: cell resume {store.directory}", soft_wrap=True)
    else:
        console.print(f"[yellow]paused[/yellow]: {escape(result.detail)}\nfix it, then: cell resume {store.directory}",
                      soft_wrap=True)
    return result.exit_code


def _live_option(text: str | None):
    """``--live``'s address (None without it); a bad one is refused naming the option."""
    if text is None:
        return None
    from cell.config import parse_live_address
    try:
        return parse_live_address(text)
    except ValueError as err:
        raise InputError("command line", str(err), field="--live") from None


def _live_server(cell: str, address, origins):
    """A view-only ``cell.live.LiveServer`` at ``address`` (None: none); a port it cannot take
    is refused as bad input, before anything is created."""
    if address is None:
        return None
    from cell.live import LiveServer
    try:
        return LiveServer(cell, address, origins=origins)
    except RuntimeError as err:        # cell.live_ws.ServeError: the port is taken, the host unknown
        raise InputError("command line", f"cannot serve the live view at {address}: {err}", field="--live") from None


def cmd_run(args: argparse.Namespace, console: Console) -> int:
    if args.dry_run:
        return _dry_run(args, console)
    if args.speed_scale is not None:
        raise InputError("command line", "--speed-scale is for --dry-run (a campaign measures at the configured "
                                         "speed)", field="--speed-scale")
    return _campaign(args, console, resumed=False)


def _dry_run(args: argparse.Namespace, console: Console) -> int:
    """``cell run --dry-run``: ``cell.dry_run`` on the configured cell, with a progress bar;
    SIGTERM or Ctrl-C stops the robot (exit 4)."""
    import math
    import signal
    import threading
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn
    from cell.config import check_for_robot, load_config
    from cell.devices import open_devices
    from cell.dry_run import DEFAULT_SPEED_SCALE, DryRun, DryRunResult
    from cell.plan import load_plan
    # what a dry run cannot honour is refused, before anything opens
    for option, given in (("--campaign", args.campaign), ("--live", args.live), ("--dwell", args.dwell),
                          ("--method", args.method), ("--model", args.model), ("--loss", args.loss),
                          ("--no-solve", args.no_solve)):
        if given is not None:
            raise InputError("command line", f"--dry-run measures nothing and creates no campaign: {option} "
                                             "does not apply", field=option)
    scale = DEFAULT_SPEED_SCALE if args.speed_scale is None else args.speed_scale
    if not (math.isfinite(scale) and 0 < scale <= 1):
        raise InputError("command line", f"must be in (0, 1], got {scale:g}", field="--speed-scale")
    if args.time_scale is not None and not (math.isfinite(args.time_scale) and args.time_scale >= 0):
        raise InputError("command line", f"must be >= 0, got {args.time_scale:g}", field="--time-scale")
    config = load_config(args.config)
    plan = load_plan(args.plan)
    check_for_robot(config, plan.robot, args.config)
    devices = open_devices(config, plan, time_scale=args.time_scale, seed=args.seed)
    try:
        progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                            console=console, transient=False)
        task = progress.add_task("dry run", total=len(plan.ids))

        def on_move(index: int, total: int, pose: int) -> None:
            progress.update(task, completed=index,
                            description="dry run: done" if index == total else f"dry run: to configuration {pose}")
            if not console.is_terminal and index < total:   # a log (journald, a file) sees each move
                console.print(f"to configuration {pose} ({index + 1} of {total})", highlight=False)
        dry = DryRun(devices.robot, plan, scale, on_move=on_move)
        signals: list[int] = []

        def on_signal(signum: int, frame: object) -> None:
            if signals and signum == signal.SIGINT:
                raise KeyboardInterrupt            # a second Ctrl-C: now
            signals.append(signum)
            dry.stop()
        outcome: list[DryRunResult | BaseException] = []

        def work() -> None:
            try:
                outcome.append(dry.run())
            except BaseException as exc:           # handed to the main thread
                outcome.append(exc)
        previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
        try:
            console.print(f"dry run of {args.plan}: {len(plan.ids)} configurations at {scale:g} of the configured "
                          f"speed, nothing measured; Ctrl-C or SIGTERM stops the robot", soft_wrap=True)
            worker = threading.Thread(target=work, name="dry run", daemon=True)
            with progress:
                worker.start()
                while worker.is_alive():
                    worker.join(0.1)
                    if signals:         # again and again: a stop just before a move began would be lost
                        dry.stop()
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
    finally:
        devices.close()
    result = outcome[0]
    if isinstance(result, BaseException):
        raise result
    if result.ok:
        console.print(f"dry run finished: {result.reached} of {result.total} configurations reached", soft_wrap=True)
        return ExitCode.OK
    where = f"configuration {result.failed_at} ({result.reached + 1} of {result.total})"
    if result.stopped and signals:
        console.print(f"dry run stopped on request at {where} ({escape(result.detail)}): the robot was stopped; "
                      f"{result.reached} reached", soft_wrap=True)
        return ExitCode.STOPPED
    console.print(f"[red]dry run failed[/red] at {where}: {escape(result.detail)}", soft_wrap=True)
    return ExitCode.FAILED


def cmd_check(args: argparse.Namespace, console: Console) -> int:
    """``cell check``: ``cell.preflight`` on a worker thread, bounded by ``--timeout``; the table
    (or JSON) on standard output, the verdict in one line on standard error."""
    import json
    import math
    import threading
    from cell.config import load_config
    from cell.plan import load_plan
    from cell.preflight import CellCheck, check_cell
    if not (math.isfinite(args.timeout) and 0 < args.timeout <= 3600):
        raise InputError("command line", f"must be a number of seconds in (0, 3600], got {args.timeout:g}",
                         field="--timeout")
    config = load_config(args.config)
    plan_path = args.plan or DEMO_PLAN
    if args.plan is None and not plan_path.is_file():
        raise InputError(plan_path, "no such file (the default plan, relative to here): give --plan PLAN.yaml")
    plan = load_plan(plan_path)
    stage = ["starting"]
    outcome: list[CellCheck | BaseException] = []

    def on_stage(what: str) -> None:
        stage[0] = what

    def work() -> None:
        try:
            outcome.append(check_cell(config, plan, args.config, str(plan_path), on_stage=on_stage))
        except BaseException as exc:           # handed to the main thread
            outcome.append(exc)
    worker = threading.Thread(target=work, name="cell check", daemon=True)
    # the drivers' own log lines (canopen's "transfer aborted" of a silent node) say again what
    # the table says; the check's verdict is its one line (KINCELL_DEBUG=1 shows them)
    quiet = not os.environ.get("KINCELL_DEBUG")
    if quiet:
        logging.disable(logging.ERROR)
    try:
        worker.start()
        worker.join(args.timeout)
    finally:
        if quiet:
            logging.disable(logging.NOTSET)
    if worker.is_alive():                      # a driver without a timeout of its own: not our hang
        reason = f"no answer within {args.timeout:g} s while {stage[0]}"
        if args.json:
            print(json.dumps({"ok": False, "reason": reason, "plan": str(plan_path), "devices": [],
                              "plan_checks": []}, indent=2))
        console.print(f"[red]cannot run:[/red] {escape(reason)}", highlight=False, soft_wrap=True)
        return ExitCode.FAILED
    result = outcome[0]
    if isinstance(result, BaseException):
        raise result
    if args.json:
        print(json.dumps(result.to_dict(), indent=2))
    else:
        # not on a terminal the table is as wide as it needs (rich would cut it at 80 columns)
        Console(width=None if sys.stdout.isatty() else 10_000, emoji=False).print(result.table())
    if result.ok:
        console.print("the cell can run", highlight=False, soft_wrap=True)
        return ExitCode.OK
    console.print(f"[red]cannot run:[/red] {escape(result.reason or '')}", highlight=False, soft_wrap=True)
    return ExitCode.FAILED


def cmd_simulate_device(args: argparse.Namespace, console: Console) -> int:
    """``cell simulate-device NAME``: one protocol-level simulator (``drivers.sim.servers``) on
    a simulated world in real time, until SIGINT or SIGTERM."""
    import signal
    import threading
    from cell.simulate_device import build_simulator, is_loopback
    if not is_loopback(args.host):
        console.print(f"[yellow]warning:[/yellow] --host {escape(args.host)} is beyond loopback: the simulator "
                      "answers anyone who can reach it, without authentication", highlight=False, soft_wrap=True)
    done = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: done.set()) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        built = build_simulator(args.name, host=args.host, port=args.port, robot_path=args.robot, seed=args.seed,
                                options_path=args.config, settings=args.set)
        try:
            built.simulator.start()
        except OSError as err:                 # a port taken, an address not ours: the user's to fix
            built.simulator.close()
            raise InputError("command line", f"cannot listen on {args.host}"
                             + (f" port {args.port}" if args.port is not None else "")
                             + f": {err.strerror or err}", field="--host/--port") from None
        try:
            where = ", ".join(f"{k}={v}" for k, v in built.simulator.driver_options().items())
            console.print(f"simulating {escape(args.name)} ({built.simulator.role} for the "
                          f"{escape(built.simulator.interface)} driver, robot {escape(built.robot.name)}) on "
                          f"{escape(where)}; Ctrl-C or SIGTERM stops it", highlight=False, soft_wrap=True)
            done.wait()
        finally:
            built.simulator.close()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    console.print("stopped", highlight=False)
    return ExitCode.OK


def _print_damaged(console: Console, record) -> None:
    """What resume measures again because its record failed the integrity check, one line each
    (on stderr with the rest of the run's messages)."""
    if record.damaged:
        console.print(f"[yellow]{len(record.damaged)} damaged record(s)[/yellow] left out of the record; "
                      "measured again:", soft_wrap=True)
        for d in record.damaged:
            console.print(f"  {escape(d.describe())}", soft_wrap=True)
    for name in record.unverified_segments:
        console.print(f"[yellow]{name}[/yellow] has no seals (written before record integrity): read unverified",
                      soft_wrap=True)


def cmd_resume(args: argparse.Namespace, console: Console) -> int:
    return _campaign(args, console, resumed=True)


def cmd_record(args: argparse.Namespace, console: Console) -> int:
    import signal
    import threading
    from cell.config import load_config
    from cell.record.bus import Bus
    from cell.record.logbridge import publish_logs
    from cell.record.recorder import Recorder
    config = load_config(args.config)
    root = None if config.recorder.root is None else args.config.parent / config.recorder.root
    if root is None:
        raise InputError(args.config, "a separate recorder needs recorder.root: the directory its "
                                      "campaigns live in (announcements name a campaign there)",
                         field="recorder.root")
    if not Path(root).is_dir():
        raise InputError(args.config, f"recorder.root {root}: no such directory", field="recorder.root")
    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    with Bus(config.cell, config.bus) as bus, publish_logs(bus):
        recorder = Recorder(bus, root=root)
        console.print(f"recording kincell/{config.cell}/** under {root} (SIGTERM or Ctrl-C ends cleanly)",
                      soft_wrap=True)
        done.wait()
        recorder.close()
    return 0


def cmd_mcap(args: argparse.Namespace, console: Console) -> int:
    from cell.record.segment_reader import SegmentFormatError
    from cell.record.recovery import recover_segment
    if not args.file.is_file():
        raise InputError(args.file, "no such file")
    try:
        report = recover_segment(args.file)
    except SegmentFormatError as err:
        raise InputError(args.file, f"not an MCAP segment: {err}") from None
    if report.action == "none":
        console.print(f"{args.file}: complete, nothing to do ({report.messages} messages)", soft_wrap=True)
    else:
        console.print(f"{args.file}: recovered {report.messages} verified messages, dropped {report.dropped_bytes} "
                      f"trailing bytes and {len(report.damaged)} damaged record(s); the original is kept as "
                      f"{report.damaged_path}", soft_wrap=True)
        for d in report.damaged:
            console.print(f"  {escape(d.describe())}", soft_wrap=True)
    return 0


def cmd_plan(args: argparse.Namespace, console: Console) -> int:
    import os
    import numpy as np
    import yaml
    from cell.planning.planner import PlannerSettings, plan_campaign, plan_document
    from solver.fileio import write_text_atomic
    from solver.robotfile import load_robot
    robot = load_robot(args.robot)
    if args.iso9283:
        return _plan_iso9283(args, robot, console)
    if args.n < 1 or not 0 <= args.holdout < args.n:
        raise InputError(None, f"--n {args.n} --holdout {args.holdout}: need n >= 1 and 0 <= holdout < n")
    if args.candidates < args.n or args.restarts < 1 or args.dwell < 0:
        raise InputError(None, f"--candidates {args.candidates} --restarts {args.restarts} --dwell {args.dwell}: "
                               "need candidates >= n, restarts >= 1, dwell >= 0")
    settings = PlannerSettings(n=args.n, holdout=args.holdout, seed=args.seed, candidates=args.candidates,
                               restarts=args.restarts, dwell_s=args.dwell)
    try:
        planned = plan_campaign(robot, np.asarray(args.tracker_at, dtype=float), settings,
                                robot_dir=args.robot.resolve().parent)
    except ValueError as err:      # a collision: block it cannot use, or nothing feasible from --tracker-at
        raise InputError(args.robot, str(err)) from None
    ref = os.path.relpath(args.robot.resolve(), args.out.resolve().parent)
    doc = plan_document(planned, ref)
    write_text_atomic(args.out, f"# planned by `cell plan` for {robot.name}\n"
                      + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=120))
    o, r = planned.observability, planned.random_observability
    console.print(f"wrote {args.out}: {args.n} configurations ({args.holdout} for validation) from "
                  f"{planned.candidates} feasible candidates in {planned.time_s:.1f} s", soft_wrap=True)
    console.print(f"observability of the {o.configurations} fit configurations, {o.parameters} parameters "
                  f"(random feasible in brackets): O1 {o.O1:.4g} ({r.O1:.4g}), O2 {o.O2:.4g} ({r.O2:.4g}), "
                  f"O3 {o.O3:.4g} ({r.O3:.4g}), O4 {o.O4:.4g} ({r.O4:.4g}), O5 {o.O5:.4g} ({r.O5:.4g}), "
                  f"condition number {o.condition_number:.4g} ({r.condition_number:.4g})", soft_wrap=True)
    console.print(f"motion {planned.motion_s:.0f} s (random order {planned.random_order_motion_s:.0f} s), "
                  f"estimated campaign {planned.estimated_campaign_s / 60:.1f} min", soft_wrap=True)
    return 0


def _plan_iso9283(args: argparse.Namespace, robot: "RobotModel", console: Console) -> int:
    import numpy as np
    import yaml
    from cell.planning.iso9283 import iso_plan_document, plan_iso9283
    from solver.fileio import write_text_atomic
    if (args.cube is not None and not 0 < args.cube < 1e5) or not 0 < args.speed <= 100 or not 0 <= args.load < 1e5 \
            or args.dwell < 0:
        raise InputError(None, f"--cube {args.cube} --speed {args.speed} --load {args.load} --dwell {args.dwell}: "
                               "need a cube > 0 mm, 0 < speed <= 100 %, load >= 0 kg, dwell >= 0")
    calibrated = None
    if args.calibration is not None:
        from solver.calibfile import load_forward_model
        from solver.compensation import check_nominal
        calibrated = load_forward_model(args.calibration)
        check_nominal(robot, calibrated[0], args.robot)
    try:
        planned = plan_iso9283(robot, np.asarray(args.tracker_at, dtype=float), args.cube, speed_percent=args.speed,
                               load_kg=args.load, seed=args.seed, robot_dir=args.robot.resolve().parent,
                               calibrated=calibrated, directions=args.directions)
    except ValueError as err:
        raise InputError(args.robot, str(err)) from None
    if args.calibration is not None:
        from dataclasses import replace
        planned = replace(planned, compensated=str(args.calibration))
    ref = os.path.relpath(args.robot.resolve(), args.out.resolve().parent)
    doc = iso_plan_document(planned, ref, args.dwell)
    write_text_atomic(args.out, f"# ISO 9283 pose test planned by `cell plan --iso9283` for {robot.name}\n"
                      + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=120))
    console.print(f"wrote {args.out}: ISO 9283 cube {planned.cube_mm:g} mm (largest found "
                  f"{planned.largest_cube_mm:.0f} mm) centred at {planned.centre_mm.round(1).tolist()} mm, "
                  f"P1-P5 x {planned.cycles} cycles, speed {args.speed:g} %, load {args.load:g} kg", soft_wrap=True)
    return 0


def cmd_iso9283(args: argparse.Namespace, console: Console) -> int:
    import json
    from cell.planning.iso9283 import evaluate, same_test
    after = evaluate(args.dir)
    before = evaluate(args.before) if args.before else None
    if before is not None:
        why = same_test(before, after)
        if why:
            raise InputError(args.before / "plan.yaml", f"not the same test as {args.dir}: {why}", field="iso9283")
    if args.report:
        from cell.iso9283_report import write_report
        console.print(f"report: {write_report(after, before)}", soft_wrap=True)
    if args.json:
        from cell.iso9283_report import identities, to_json
        print(json.dumps(to_json(after, before, identities(after, before)), indent=2))
        return 0
    t = after.test
    table = Table(title=f"{t.standard} pose characteristics: cube {t.cube_mm:g} mm, speed {t.speed_percent:g} %, "
                        f"load {t.load_kg:g} kg" + (f" (before: {args.before}, after: {args.dir})" if before else ""))
    from cell.iso9283_report import table_cells
    head, rows = table_cells(after, before)
    for i, name in enumerate(head):
        table.add_column(name, justify="left" if i == 0 else "right")
    for cells in rows:
        table.add_row(*cells)
    Console(soft_wrap=True).print(table)
    return 0


def cmd_daemon(args: argparse.Namespace, console: Console) -> int:
    from cell.config import load_config
    from cell.daemon import Daemon
    config = load_config(args.config)
    daemon = Daemon(config, args.config, live=_live_option(args.live))
    console.print(f"kincell daemon for cell {config.cell!r} ready", soft_wrap=True)
    return daemon.run_forever()


def cmd_ctl(args: argparse.Namespace, console: Console) -> int:
    import json
    from cell.config import load_config
    from cell.record.bus import STATUS, Bus, BusError, BusTimeout, BusUnreachable, ctl_bus_config
    config = load_config(args.config)
    payload: dict = {}
    if args.action == "start":
        if args.plan is None:
            raise InputError(None, "ctl start needs the PLAN (its name in the daemon's plan directory)")
        payload["plan"] = args.plan
    elif args.plan is not None:
        raise InputError(None, f"ctl {args.action} takes no PLAN (got {args.plan!r})")
    for key, value in (("campaign", args.campaign), ("dwell", args.dwell), ("time_scale", args.time_scale),
                       ("seed", args.seed), ("method", args.method), ("model", args.model), ("loss", args.loss)):
        if value is not None:
            payload[key] = value
    if args.no_solve:
        payload["no_solve"] = True
    if args.action == "watch" and not 0.05 <= args.interval <= 60:
        raise InputError(None, f"must be between 0.05 and 60 seconds, got {args.interval}", field="--interval")
    cell, bus_config = args.cell or config.cell, ctl_bus_config(config.bus)
    where = ", ".join(bus_config.connect)
    start = "cell daemon" + (f" --config {args.config}" if args.config else "")
    # status is the daemon's readable ``status`` key (an observer may read it; cmd/** it may not)
    key = STATUS if args.action == "status" else f"cmd/{args.action}"
    present = False        # the daemon's token is there, yet no reply: the ACL dropped the query
    try:
        with Bus(cell, bus_config) as bus:
            if args.action == "watch":
                from cell.console import watch
                return watch(bus, console, interval_s=args.interval, timeout_s=args.timeout)
            try:
                reply = bus.request(key, payload or None, timeout_s=args.timeout)
            except BusTimeout:
                present = bus.is_alive()
                raise
    except BusUnreachable:
        refused = f" (or it refused user {bus_config.user!r})" if bus_config.user else ""
        console.print(f"[red]failed:[/red] no daemon of cell {escape(repr(cell))} is reachable at {escape(where)}"
                      f"{escape(refused)}; start one with `{escape(start)}`", highlight=False, soft_wrap=True)
        return ExitCode.FAILED
    except BusTimeout:
        if present:
            who = f"user {bus_config.user!r}" if bus_config.user else "a client without credentials"
            console.print(f"[red]refused:[/red] the daemon of cell {escape(repr(cell))} is on the bus at "
                          f"{escape(where)} but did not answer {escape(key)}: {escape(who)} may not "
                          f"{escape(args.action)} it (the ACL drops the request) or it is busy",
                          highlight=False, soft_wrap=True)
            return 2
        console.print(f"[red]failed:[/red] no daemon of cell {escape(repr(cell))} answered at {escape(where)} "
                      f"(is it running, and may you command it?); start one with `{escape(start)}`",
                      highlight=False, soft_wrap=True)
        return ExitCode.FAILED
    except BusError as err:          # an error reply: the daemon refused the request, and says why
        console.print(f"[red]refused:[/red] {escape(str(err))}", highlight=False, soft_wrap=True)
        return ExitCode.BAD_INPUT
    if args.action == "status" and not args.json:
        from cell.console import status_block
        Console(emoji=False, highlight=False, soft_wrap=True).print(status_block(reply), markup=False)
        return 0
    print(json.dumps(reply, indent=2))
    return 0


def cmd_compensate(args: argparse.Namespace, console: Console) -> int:
    if args.program is not None:
        return _compensate_program(args, console)
    if args.frames is not None:
        raise InputError(args.frames, "--frames is for robot programs (--program)")
    from solver.compensation import compensate_file
    rep = compensate_file(args.calibration, args.out, joints=args.joints, poses=args.poses, nominal=args.nominal)
    console.print(f"wrote {rep.out}: {rep.rows} targets, largest correction {rep.max_correction_deg:.4f} deg, "
                  f"reached to {rep.max_position_error_mm:.1e} mm / {rep.max_rotation_error_rad:.1e} rad "
                  f"({rep.iterations} iterations)", soft_wrap=True)
    return 0


def _compensate_program(args: argparse.Namespace, console: Console) -> int:
    import json
    from rich.table import Table
    from solver.programs import compensate_program
    summary = compensate_program(args.calibration, args.program, args.out, nominal=args.nominal,
                                 frames=args.frames).summary()
    if args.json:
        print(json.dumps(summary))
        return 0
    table = Table(title=f"{args.program} -> {args.out} ({summary['language']})")
    for col in ("target", "where", "kind", "correction mm", "correction mrad"):
        table.add_column(col, justify="left" if col in ("target", "where", "kind") else "right")
    for row in summary["per_target"]:
        table.add_row(escape(row["target"]), escape(f"{Path(row['file']).name}:{row['line']}:{row['column']}"),
                      row["kind"],
                      f"{row['correction_mm']:.3f}", f"{row['correction_mrad']:.3f}")
    console.print(table)
    for row in summary["left"]:
        console.print(f"{escape(row['file'])}:{row['line']}:{row['column']}: {escape(row['target'])}: {row['reason']}",
                      soft_wrap=True)
    console.print(f"{summary['targets']} targets compensated, mean / max correction "
                  f"{summary['mean_correction_mm']:.3f} / {summary['max_correction_mm']:.3f} mm, "
                  f"{summary['mean_correction_mrad']:.3f} / {summary['max_correction_mrad']:.3f} mrad; "
                  f"{summary['left_as_is']} left as is, 0 refused", soft_wrap=True)
    return 0


def cmd_recalibrate(args: argparse.Namespace, console: Console) -> int:
    import json
    from cell.config import load_config
    from cell.recalibrate import CampaignIncomplete, RecalibrateOptions, recalibrate
    from cell.intent import RunOptions, RunRequest
    request = RunRequest.of({"seed": args.seed, "dwell_s": args.dwell, "time_scale": args.time_scale})
    config = load_config(args.config)
    options = RecalibrateOptions(args.tolerance_mm, RunOptions(**request.model_dump(exclude_none=True), solve=False))
    try:
        rec = recalibrate(args.plan, args.baseline, config, args.campaign, options, args.config)
    except CampaignIncomplete as err:
        console.print(f"[red]failed:[/red] {escape(str(err))}", soft_wrap=True)
        return ExitCode.FAILED
    c = rec.comparison
    table = Table(title=f"recalibration of {rec.baseline.path} ({rec.baseline.method}, model {rec.baseline.combination})")
    for col in ("model on the new readings", "poses", "RMSE mm", "max mm"):
        table.add_column(col, justify="left" if col.startswith("model") else "right")
    labels = {"baseline_as_found": "baseline, tracker frame as in its file", "baseline": "baseline, tracker re-registered",
              "baseline_validation": "baseline, held-out poses", "new": "new calibration, all poses",
              "new_fit": "new calibration, fitted poses", "new_validation": "new calibration, held-out poses"}
    for name, acc in c.accuracy.items():
        table.add_row(labels.get(name, name), str(acc.n_poses), f"{acc.rmse_mm:.4f}", f"{acc.max_mm:.4f}")
    console.print(table)
    console.print(f"compared: {c.compared}", soft_wrap=True)
    moved = ", ".join(f"{d.name} {d.delta:+.4g} {d.unit} (3σ {d.threshold:.2g})" for d in c.significant) or "none"
    console.print(f"tracker frame re-registered: {c.base_shift_mm:.2f} mm / {c.base_shift_deg:.3f} deg from the baseline's; "
                  f"significant drift: {moved}", soft_wrap=True)
    verdict = (f"baseline holds (RMSE {c.accuracy['baseline'].rmse_mm:.4f} mm <= {c.tolerance_mm:g} mm)" if c.holds
               else f"baseline no longer holds (RMSE {c.accuracy['baseline'].rmse_mm:.4f} mm > {c.tolerance_mm:g} mm): "
                    f"wrote {rec.calibration}")
    console.print(f"{verdict}; comparison in {rec.report}", soft_wrap=True)
    if args.json:
        sys.stdout.write(json.dumps(rec.summary()) + "\n")
    return rec.exit_code


def cmd_router(args: argparse.Namespace, console: Console) -> int:
    from cell.fleet.router import banner, load_router_config, run_router
    cfg = load_router_config(args.config)
    return run_router(cfg, lambda: console.print(banner(cfg), soft_wrap=True, highlight=False, markup=False))


def _fleet_bus(config_path: Path | None, who: str, max_message_bytes: int | None = None) -> Any:
    """The fleet tool's session: the config's bus section (a client of the router)."""
    from cell.config import load_config
    from cell.record.bus import Bus
    bus = load_config(config_path).bus
    if not bus.connect:
        raise InputError(config_path, f"cell {who} joins a router: give --config with bus.connect "
                                      f"(and user, password_file)", field="bus.connect")
    return Bus(who, bus, max_message_bytes)


def cmd_archive(args: argparse.Namespace, console: Console) -> int:
    import json
    import math
    import signal
    import threading
    from cell.fleet.archive import RX_MESSAGE_BYTES, Archive, Limits
    for flag, value in (("--campaign-mb", args.campaign_mb), ("--cell-gb", args.cell_gb),
                        ("--cell-budget-s", args.cell_budget_s)):
        if not (math.isfinite(value) and value > 0):
            raise InputError(None, f"{flag} {value:g}: must be a positive number")
    limits = Limits(campaign_bytes=int(args.campaign_mb * (1 << 20)), cell_bytes=int(args.cell_gb * (1 << 30)),
                    cell_budget_s=args.cell_budget_s)
    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    with _fleet_bus(args.config, "archive", RX_MESSAGE_BYTES) as bus:
        archive = Archive(bus, args.root, solve=args.solve, limits=limits)
        console.print(f"archiving every cell's campaigns under {args.root}", soft_wrap=True)
        done.wait()
        archive.close()
    print(json.dumps(archive.stats.to_dict()))
    return 0


def cmd_fleet(args: argparse.Namespace, console: Console) -> int:
    import json
    from cell.fleet import commands as fc
    if args.fleet_command == "lab":
        from cell.fleet.lab import lab_command
        console.print(lab_command(args.dir, fc.parse_cells(args.cells), args.plans, args.port),
                      highlight=False, markup=False, soft_wrap=True)
        return 0
    if args.fleet_command == "status":
        with _fleet_bus(args.config, "fleet") as bus:
            rows = fc.fleet_status(bus, recalibrations=args.recalibrations)
        if args.json:
            print(json.dumps(rows, indent=2))
        else:
            # not on a terminal the table is as wide as it needs (rich would cut it at 80 columns)
            Console(width=None if sys.stdout.isatty() else fc.PIPE_WIDTH).print(fc.status_table(rows))
        return 0
    cells = fc.parse_cells(args.cells)
    from rich.progress import Progress
    with _fleet_bus(args.config, "fleet") as bus, Progress(console=console, transient=not console.is_terminal) as bar:
        tasks = {c: bar.add_task(c, total=None) for c in cells}

        def on_progress(cell: str, status: dict) -> None:
            p = status.get("progress") or {}
            bar.update(tasks[cell], completed=p.get("done", 0), total=p.get("total"),
                       description=f"{cell} {status.get('state')}")
        results = fc.fleet_recalibrate(bus, cells, args.plan, args.baselines, args.out,
                                       args.tolerance_mm, args.timeout, on_progress)
    code = fc.aggregate_exit(results)
    if args.json:
        print(json.dumps({"exit_code": code, "cells": [r.to_dict() for r in results]}, indent=2))
    else:
        for r in results:
            changed = ", ".join(d["name"] for d in r.significant)
            console.print(f"{r.cell}: {r.verdict} (exit {r.exit_code})" + (f"; changed: {changed}" if changed else "")
                          + (f"; {r.detail}" if r.detail else ""), highlight=False, soft_wrap=True)
    return code


COMMANDS = {"router": cmd_router, "archive": cmd_archive, "fleet": cmd_fleet, "daemon": cmd_daemon, "ctl": cmd_ctl, "run": cmd_run, "resume": cmd_resume, "record": cmd_record, "mcap": cmd_mcap, "plan": cmd_plan,
            "solve": cmd_solve, "compare": cmd_compare, "predict": cmd_predict, "simulate": cmd_simulate,
            "report": cmd_report, "compensate": cmd_compensate, "recalibrate": cmd_recalibrate,
            "iso9283": cmd_iso9283, "check": cmd_check, "simulate-device": cmd_simulate_device}


@contextmanager
def _terminal_logging(console: Console, level: int) -> Iterator[None]:
    """The process's log on standard error while a command runs: rich's handler on a terminal
    (it shares the console, so records appear above a progress bar), plain timestamped lines
    otherwise (journald, files). Either way a message is printed as it is: no markup, no emoji
    (``file.yaml:100:`` stays literal)."""
    handler: logging.Handler
    if console.is_terminal:
        from rich.logging import RichHandler
        handler = RichHandler(console=console, markup=False, show_path=False, rich_tracebacks=False)
    else:
        handler = logging.StreamHandler(console.file)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    handler.setLevel(level)
    root = logging.getLogger()
    previous = root.level
    root.addHandler(handler)
    root.setLevel(min(previous, level) if previous else level)
    try:
        yield
    finally:
        root.removeHandler(handler)
        root.setLevel(previous)


# a file system that refuses (full, read-only, no permission) is the user's place to fix, as bad
# input is: exit 2, one line naming the path (cell.campaign refuses most of them before it creates)
REFUSED_BY_THE_SYSTEM = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM})


def main(argv: Sequence[str] | None = None) -> int:
    # made per run: rich fixes colour and width when built; no emoji, so "plan.yaml:100:" is not 💯
    console = Console(stderr=True, emoji=False)
    if console.color_system is None:     # no colours: rich's highlighting (its regexes, ~4 ms) shows nothing
        console = Console(stderr=True, emoji=False, highlight=False)
    # pydantic looks for plugins in every installed distribution's entry points when it builds
    # the first schema (~10 ms); the cell's file schemas are for the cell alone
    os.environ.setdefault("PYDANTIC_DISABLE_PLUGINS", "__all__")
    words = sys.argv[1:] if argv is None else list(argv)
    args = _parser(words[0] if words and words[0] in COMMANDS else None).parse_args(words)
    from threadpoolctl import threadpool_limits
    try:
        # one BLAS thread for every command: the cell's matrices are small (kernels <= 1,000 square,
        # Jacobians a few columns wide), and threaded OpenBLAS on a busy two-core machine measured
        # 90x slower for an 800-square inverse (1,090 ms against 12 ms at load 4)
        with _terminal_logging(console, logging.INFO if args.command == "daemon" else logging.WARNING), \
                threadpool_limits(limits=1, user_api="blas"):
            return COMMANDS[args.command](args, console)
    except InputError as err:
        # soft_wrap: never break "file:line: field:" across lines (rich wraps at 80 columns off a tty)
        console.print(f"[red]error:[/red] {escape(str(err))}", highlight=False, soft_wrap=True)
        return ExitCode.BAD_INPUT
    except KeyboardInterrupt:
        console.print("interrupted")
        return ExitCode.FAILED
    except Exception as err:  # anything else is ours to fix; show the trace only when asked
        if os.environ.get("KINCELL_DEBUG"):
            raise
        if isinstance(err, OSError) and err.errno in REFUSED_BY_THE_SYSTEM:    # where the user pointed us
            where = f"{err.filename}: " if err.filename else ""
            console.print(f"[red]error:[/red] {escape(where + (err.strerror or str(err)))}", highlight=False,
                          soft_wrap=True)
            return 2
        console.print(f"[red]failed:[/red] {type(err).__name__}: {escape(str(err))}  (KINCELL_DEBUG=1 shows the trace)",
                      highlight=False, soft_wrap=True)
        return ExitCode.FAILED


# allocations (net) between collections of the cyclic collector's youngest generation (``run``)
GC_YOUNGEST = 5000


def run() -> NoReturn:
    """The ``cell`` program (``[project.scripts]``, ``python -m cell.cli``): ``main`` on the
    command line, with two settings of the cyclic garbage collector for this process alone (a
    program that calls ``main`` keeps its own).

    - Its youngest generation is collected every GC_YOUNGEST allocations, not CPython 3.11's 700
      (3.13 took 2,000). A command's imports make ~5x10^4 objects that live as long as the
      process, and at 700 the collector walked them again and again while they were made: ~100 ms
      of wall time, much of it cache misses, in a 100-pose ``cell solve`` of ~0.6 s (median of 20
      interleaved runs). What is left to collect waits a little longer, a few thousand objects.
    - On the way out, what the process made is frozen (``gc.freeze``), so the interpreter's last
      collections, which look for cycles among every object of a process about to end, skip them
      (~50 ms more). Cyclic garbage left at exit is then not finalised: nothing here relies on that
      (files, sessions and recordings are closed where they are used; Python promises no
      finalisers at exit either)."""
    gc.set_threshold(GC_YOUNGEST, *gc.get_threshold()[1:])
    code = main()
    gc.freeze()
    sys.exit(code)


if __name__ == "__main__":
    run()
