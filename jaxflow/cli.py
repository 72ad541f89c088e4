"""Command line: ``jaxflow simulate | calibrate | profile | sample | compare | design | figures |
bench``.

Errors in the input end the program with exit code 2 and one line naming the parameter, its value
and the valid range; no output file is written unless the whole run succeeded (files are written
to a temporary name and renamed). Output paths are checked before any work starts: an output on
an input or on another output, a device or a FIFO is refused, a symlink is written through
(:func:`jaxflow._files.check_outputs`). Ctrl-C prints one line and exits with 130.
"""

from __future__ import annotations

import argparse
import atexit
import json
import math
import os
import re
import shutil
import sys
import tempfile
import time

from jaxflow._files import check_outputs, clean_stale, commit, commit_all, staged, staging_prefix
from jaxflow._progress import Progress, wanted
from jaxflow._provenance import provenance
from jaxflow.sources import OPTIONAL_TERMS
from jaxflow.timegrid import INTERFACE_CHOICES

PROFILE_CHOICES = ("linear", "exponential", "bagnold")
RHEOLOGY_CHOICES = ("inviscid", "constant", "mu-i")


# argparse takes "-1e-5" for an option (its number pattern has no exponent); accept it as a value
# so that a negative viscosity gets the range message rather than "expected one argument".
_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = _NUMBER

    def error(self, message):  # one line, exit code 2, no usage dump
        self.exit(2, f"{self.prog}: error: {one_line(message)}\n")


def one_line(message):
    """A message on one line: newlines (e.g. inside a file name) are shown escaped."""
    return str(message).replace("\r", "\\r").replace("\n", "\\n")


def readable(message):
    """:func:`one_line`, with integers of more than 15 digits (a step count of 1e302 was printed
    with all its 303 digits) shown as 1.39e+302."""
    return re.sub(r"(?<![\w.])\d{16,}(?![\w.])", lambda m: f"{float(m.group()):.3g}",
                  one_line(message))


class Interrupted(Exception):
    """Ctrl-C, with the line that says what was kept."""


# Planning arithmetic that over- or underflows (e.g. --h 1e-300: dZ^2 = 0 in the CFL step) is an
# input beyond what the solver computes, not a crash.
ARITHMETIC = (ArithmeticError,)


def _outputs(args, *names):
    """(option, path) of each output option given (an empty path is refused, not skipped)."""
    return [(f"--{n.replace('_', '-')}", getattr(args, n)) for n in names
            if getattr(args, n, None) is not None]


def _dump_json(record, tmp):
    try:
        text = json.dumps(record, indent=1, allow_nan=False)
    except ValueError as err:  # a NaN or an infinity: refused, not written as a NaN token
        raise ValueError(f"the results hold a number that is not finite ({err}); nothing "
                         "written") from None
    with open(tmp, "w") as f:
        f.write(text)


def _times(text):
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--snapshots = {text!r} must be comma-separated times in seconds") from None


def build_parser():
    parser = _Parser(prog="jaxflow", description="Static/flowing free-interface model "
                     "(Lusso, Bouchut, Ern, Mangeney 2017).")
    from jaxflow._version import __version__

    parser.add_argument("--version", action="version", version=f"jaxflow {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    s = sub.add_parser("simulate", help="forward simulation of one scene")
    s.add_argument("--theta", type=float, default=22.0, help="slope angle [deg] (22)")
    s.add_argument("--delta", type=float, default=26.0, help="friction angle [deg] (26)")
    s.add_argument("--h", type=float, default=0.02, help="layer thickness [m] (0.02)")
    s.add_argument("--b0", type=float, default=0.005, help="initial static layer [m] (0.005)")
    s.add_argument("--profile", choices=PROFILE_CHOICES, default="linear",
                   help="initial velocity profile, section 3.2 (linear)")
    s.add_argument("--rheology", choices=RHEOLOGY_CHOICES, default="constant", help="(constant)")
    s.add_argument("--nu", type=float, default=5e-5, help="kinematic viscosity [m^2/s] (5e-5)")
    s.add_argument("--mu2-deg", type=float, default=28.0,
                   help="mu(I) large-I friction angle [deg] (28); mu-i rheology only")
    s.add_argument("--scheme", choices=("auto", "analytic", "projection", "moving-interface"),
                   default="auto", help="(auto: exact for inviscid, projection otherwise)")
    s.add_argument("--preset", choices=("fast", "default", "fine"), default="default",
                   help="accuracy preset for nz, courant, stepping, dtype and record-every "
                        "(default); see docs/speed_accuracy.md for each one's error and cost")
    s.add_argument("--nz", type=int, default=None, help="number of cells (preset: 200)")
    s.add_argument("--stepping", choices=("explicit", "implicit"), default=None,
                   help="projection time step: explicit eq. (29) or implicit backward Euler with "
                        "an exact obstacle solve, constant nu only (preset: explicit)")
    s.add_argument("--t-end", type=float, default=None,
                   help="end time [s] (default: until the layer stops, at most 100 s)")
    s.add_argument("--snapshots", type=_times, default=None,
                   help="times [s] of U(Z) profiles, e.g. 0,0.5,1 (default: 0, 1/4, 1/2, 3/4 of "
                        "the run)")
    s.add_argument("--dtype", choices=("float64", "float32"), default=None,
                   help="(preset: float64)")
    s.add_argument("--courant", type=float, default=None,
                   help="2 nu dt/dZ^2 (preset: 0.9): in (0, 1] for explicit steps (eq. 30), up to "
                        "1e6 for implicit ones; the CFL number of eq. (25) for the "
                        "moving-interface scheme")
    s.add_argument("--dt-max", type=float, default=1e-4,
                   help="largest (and first) step of the moving-interface scheme [s] (1e-4)")
    s.add_argument("--record-every", type=int, default=None,
                   help="record b every this many steps (preset: 1)")
    s.add_argument("--interface", choices=INTERFACE_CHOICES, default="auto",
                   help="b of the momentum balance (momentum: a source constant in depth; auto, "
                        "the default: momentum where the source is one number and the dtype "
                        "float64, else continuous) or reconstructed from U (continuous: "
                        "differentiable form of eq. 32; eq32; eq31)")
    for term in OPTIONAL_TERMS:  # the source terms beyond eq. (14), from their metadata
        for p in term.parameters:
            s.add_argument(p.flag, type=float, default=p.default, metavar=p.name.upper(),
                           help=f"{p.help} [{p.unit}] ({p.default:g})")
    s.add_argument("--source-file", metavar="PATH",
                   help="a measured S(t): two columns t,S (s, m/s^2; header t,S optional; "
                        "commas, semicolons, tabs or spaces; unsorted rows sorted and rows at one "
                        "t averaged, each with a warning), linear between its points and held "
                        "after the last; it replaces eq. (14) (side walls still add)")
    s.add_argument("--json", metavar="PATH", help="write the results as JSON")
    s.add_argument("--plot", metavar="PATH", help="write b(t) and U(Z) as a PNG")
    s.add_argument("--csv", metavar="DIR", help="write b.csv (t,b) and U.csv (t,Z,U) into DIR")
    s.add_argument("--csv-after-stop", action="store_true",
                   help="b.csv continues after the stop (default: it ends at the stop)")
    s.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    c = sub.add_parser("calibrate", help="fit nu, delta or mu2 to a data set (a campaign TOML)")
    c.add_argument("campaign", help="campaign file, see calibration/README.md")
    c.add_argument("--json", metavar="PATH",
                   help="result record (default: results/<campaign name>.json)")
    c.add_argument("--plot", metavar="PATH", help="model against data (default: next to --json)")
    c.add_argument("--resume", action="store_true",
                   help="continue a killed run from its last saved step")
    c.add_argument("--plot-only", action="store_true",
                   help="redraw the plot from the record at --json (after a kill while plotting)")
    c.add_argument("--progress", action="store_true",
                   help="elapsed time and time left on each step's line even when stderr is not "
                        "a terminal")
    c.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    pr = sub.add_parser("profile", help="profile likelihoods of a campaign's free parameters: "
                        "chi2 minimised over the others along a grid of each")
    pr.add_argument("campaign", help="campaign file, see calibration/README.md")
    pr.add_argument("--json", metavar="PATH",
                    help="profile record (default: results/<campaign name>_profile.json)")
    pr.add_argument("--plot", metavar="PATH",
                    help="delta chi2 against each parameter (default: next to --json)")
    pr.add_argument("--points", type=int, default=21,
                    help="grid values of each parameter, the best fit's added (21)")
    pr.add_argument("--progress", action="store_true",
                    help="a line per grid point on stderr even when it is not a terminal")
    pr.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    sa = sub.add_parser("sample", help="posterior of a campaign's free parameters by NUTS "
                        "(BlackJAX: pip install \".[bayes]\")")
    sa.add_argument("campaign", help="campaign file, see calibration/README.md")
    sa.add_argument("--json", metavar="PATH",
                    help="posterior record (default: results/<campaign name>_sample.json)")
    sa.add_argument("--plot", metavar="PATH", help="corner plot (default: next to --json)")
    sa.add_argument("--chains", type=int, default=4, help="chains (4)")
    sa.add_argument("--chain-method", choices=("auto", "vectorized", "sequential"),
                    default="auto",
                    help="run the chains at once under vmap (vectorized) or one after another "
                    "(sequential: no step the solver can skip is paid for); auto, the default: "
                    "sequential on a single CPU device, else vectorized (docs/sampler_cost.md)")
    sa.add_argument("--draws", type=int, default=1000, help="draws per chain (1000)")
    sa.add_argument("--warmup", type=int, default=1000,
                    help="window-adaptation steps per chain (1000)")
    sa.add_argument("--seed", type=int, default=0, help="random seed (0)")
    sa.add_argument("--from", dest="from_fit", metavar="FIT.json",
                    help="start from this fit record of the campaign instead of fitting first")
    sa.add_argument("--progress", action="store_true",
                    help="progress lines on stderr even when it is not a terminal")
    sa.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    co = sub.add_parser("compare", help="fit several campaigns (models) of one data set and "
                        "compare chi2, AIC and BIC")
    co.add_argument("campaigns", nargs="+", metavar="CAMPAIGN", help="campaign files (two or more)")
    co.add_argument("--json", metavar="PATH", help="write the comparison as JSON")
    co.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    de = sub.add_parser("design", help="rank candidate observations by how much they would "
                        "shrink the uncertainty (D-optimal gain at the best fit)")
    de.add_argument("campaign", help="campaign file, see calibration/README.md")
    de.add_argument("--candidates", metavar="FILE", required=True,
                    help="candidate observations ([[candidate]] tables, calibration/README.md)")
    de.add_argument("--json", metavar="PATH", required=True, help="ranking record")
    de.add_argument("--pick", type=int, default=1, help="greedy best K together (1)")
    de.add_argument("--from", dest="from_fit", metavar="FIT.json",
                    help="use this fit record of the campaign instead of fitting first")
    de.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    f = sub.add_parser("figures", help="recompute the paper's Figures 5, 10-16 and Table 1")
    f.add_argument("--out", default="figures", help="output folder (figures)")
    f.add_argument("--only", metavar="LIST",
                   help="some of them: figure numbers or table1, e.g. 5,13 (default: all)")
    f.add_argument("--progress", action="store_true",
                   help="a line per figure (elapsed, time left) on stderr even when it is not a "
                        "terminal")
    f.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    b = sub.add_parser("bench", help="time a forward run and a gradient against a C loop")
    b.add_argument("--quick", action="store_true", help="fewer repetitions (under a minute)")
    b.add_argument("--json", metavar="PATH", help="write the measurements as JSON")
    b.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    return parser


def scene_from_args(args):
    from jaxflow import validation
    from jaxflow.profiles import PROFILES
    from jaxflow.rheology import RHEOLOGIES
    from jaxflow.scene import Scene

    # theta, delta, h, b0 and nu are checked by jaxflow.plan (scene.validate); mu2 is checked here
    # in the degrees the user typed.
    if args.rheology == "mu-i":
        validation.check_range("mu2-deg", args.mu2_deg, args.delta, 56.3, low_open=True,
                               high_open=True, unit="deg (mu2 must exceed mu_s = tan delta)")
    cls = RHEOLOGIES[args.rheology]  # its parameters from the options of the same name
    rheology = cls(**{p.field: float(p.to_field(getattr(args, p.name, p.default)))
                      for p in cls.parameters})
    return Scene.from_degrees(args.theta, args.delta, h=args.h, b0=args.b0,
                              profile=PROFILES[args.profile](), rheology=rheology,
                              source=source_from_args(args))


def source_from_args(args):
    """eq. (14), or the --source-file series, plus every optional term given a non-default
    value (a front of amplitude 0, walls of friction 0 add nothing and are left out)."""
    from jaxflow import sources

    if args.source_file:  # read as a digitised curve: each fix-up (sorted, averaged) a warning
        from jaxflow.calibrate.curves import CurveFormat, read_curve

        curve = read_curve(args.source_file, CurveFormat(kind="source"), args.h)
        for note in curve.notes:
            warn(note)
        source = sources.Tabulated(times=curve.x, values=curve.y, quantity="S")
    else:
        source = sources.Friction()
    for term in OPTIONAL_TERMS:
        values = {p.field: p.check(getattr(args, p.name)) for p in term.parameters}
        first = term.parameters[0]
        if values[first.field] != first.default:
            source = source + term(**values)
    return source


NO_STOP_HORIZON = 10.0  # s: how long a layer that never stops is simulated without --t-end


def warn(message):
    """One line on stderr, whatever --quiet says: what the run ignored or chose for the user."""
    print(f"jaxflow: warning: {one_line(message)}", file=sys.stderr)


def run_simulate(args, log):
    import jax

    from jaxflow import timegrid
    from jaxflow.plotting import plot_solution
    from jaxflow.scene import validate
    from jaxflow.simulate import simulate

    outputs = _outputs(args, "json", "plot")
    if args.csv is not None:
        if args.csv == "":
            raise ValueError("--csv is empty; give a folder")
        outputs += [("--csv", os.path.join(args.csv, name)) for name in ("b.csv", "U.csv")]
    check_outputs(outputs, [("--source-file", args.source_file)] if args.source_file else ())
    scene = scene_from_args(args)
    t_end = args.t_end
    if t_end is None and not math.isfinite(timegrid.stopping_bound(validate(scene))):
        t_end = NO_STOP_HORIZON
        warn(f"the layer never stops (S <= 0 for good: theta >= delta, eq. 11, or the source); "
             f"running to t = {t_end:g} s: give --t-end for another end")
    plan = timegrid.plan(scene, scheme=args.scheme, preset=args.preset, nz=args.nz,
                         t_end=t_end, snapshots=args.snapshots, courant=args.courant,
                         record_every=args.record_every, dtype=args.dtype,
                         interface=args.interface, dt_max=args.dt_max, stepping=args.stepping)
    for option, applies in (("--nu", args.rheology == "constant"),
                            ("--mu2-deg", args.rheology == "mu-i"),
                            ("--dt-max", plan.scheme == "moving-interface"),
                            ("--interface", plan.scheme == "projection"),
                            ("--stepping", plan.scheme == "projection"),
                            ("--courant", plan.scheme != "analytic")):
        if option in args.given and not applies:
            warn(f"{option} does not apply to rheology '{args.rheology}' with scheme "
                 f"'{plan.scheme}'; ignored")
    steps = (f"steps of at most {plan.dt:.3g} s" if plan.scheme == "moving-interface"
             else f"{plan.n_steps} steps of {plan.dt:.3g} s")
    log(f"jaxflow: {plan.reason}; nz = {plan.nz}, {steps} to t = {plan.t_end:.4g} s")
    start = time.perf_counter()
    sol = jax.block_until_ready(simulate(scene, plan=plan))
    wall = time.perf_counter() - start
    t_stop = float(sol.t_stop)
    log(f"jaxflow: done in {wall:.3g} s (including compilation); t_stop = "
        + (f"{t_stop:.4g} s" if math.isfinite(t_stop) else "not stopped") +
        f", b_min = {float(sol.b_min):.4g} m at t_c = {float(sol.t_c):.4g} s")
    record = {"scheme": sol.scheme, "scene": scene.to_dict(), **sol.to_dict(),
              "source": scene.source.describe(), "wall_time_s": wall,
              "provenance": provenance([args.source_file])}
    record["units"] = {"t": "s", "b": "m", "Z": "m", "U": "m/s", "t_stop": "s", "t_c": "s",
                       "b_min": "m", "angles": "deg", "nu": "m^2/s", "wall_time_s": "s"}
    writes = []
    if args.json is not None:
        writes.append((args.json, lambda tmp: _dump_json(record, tmp)))
    if args.plot is not None:
        title = (f"theta = {args.theta:g} deg, delta = {args.delta:g} deg, {args.profile}, "
                 f"{scene.rheology.name}" + (f" nu = {args.nu:g} m^2/s"
                                             if args.rheology == "constant" else ""))
        writes.append((args.plot, lambda tmp: plot_solution(sol, tmp, title)))
    if args.csv is not None:
        writes += [(os.path.join(args.csv, name), write)
                   for name, write in _tidy_csv(sol, args.csv_after_stop).items()]
    for path in commit_all(writes):
        log(f"jaxflow: wrote {path}")
    return 0


def _tidy_csv(sol, after_stop=False):
    """{file name: writer} of b(t) (t,b; up to the stop unless ``after_stop``) and of the
    profiles U(Z, t) (t,Z,U, one row per time and height), SI units."""
    import numpy as np

    t, b = np.asarray(sol.t, float), np.asarray(sol.b, float)
    t_stop = float(sol.t_stop)
    if not after_stop and math.isfinite(t_stop):
        last = int(np.searchsorted(t, t_stop, side="right"))  # the first record at rest, kept
        t, b = t[:last + 1], b[:last + 1]
    Z = np.asarray(sol.Z, float)
    rows = [(ts, z, u) for ts, U in zip(np.asarray(sol.snapshot_times, float),
                                        np.asarray(sol.U, float), strict=True)
            for z, u in zip(Z, U, strict=True)]
    head = f"# jaxflow simulate ({sol.scheme}), SI units\n"

    def writer(header, values):
        def write(tmp):
            with open(tmp, "w") as f:
                f.write(head + header + "\n")
                f.writelines(",".join(f"{x:.9g}" for x in row) + "\n" for row in values)
        return write
    return {"b.csv": writer("t,b", zip(t, b, strict=True)), "U.csv": writer("t,Z,U", rows)}


def _record_paths(args, suffix=""):
    """(json path, plot path, their option names) of a campaign command: ``--json`` or
    results/<campaign><suffix>.json, ``--plot`` or the PNG next to it."""
    stem = os.path.splitext(os.path.basename(args.campaign))[0]
    json_path = (args.json if args.json is not None
                 else os.path.join("results", f"{stem}{suffix}.json"))
    plot_path = (args.plot if args.plot is not None
                 else os.path.splitext(json_path)[0] + ".png")
    return (json_path, plot_path, "--json" if args.json is not None else "--json (default)",
            "--plot" if args.plot is not None else "--plot (default: next to --json)")


def _campaign_inputs(args, campaign):
    """The files a campaign command reads, named for check_outputs."""
    return [("campaign", args.campaign),
            *(("data set file", path) for path in campaign.dataset.files)]


def run_calibrate(args, log):
    from jaxflow.calibrate import Misfit, calibrate, load_campaign
    from jaxflow.calibrate.fit import checkpoint_path
    from jaxflow.calibrate.report import plot_fit, read_record

    if args.plot_only and args.resume:
        raise ValueError("--plot-only redraws the plot of a finished record; it takes no --resume")
    campaign = load_campaign(args.campaign)
    for note in campaign.dataset.notes:  # what the loader fixed up in the data files
        warn(note)
    json_path, plot_path, json_option, plot_option = _record_paths(args)
    inputs = _campaign_inputs(args, campaign)
    if args.plot_only:  # the record is read: an input
        check_outputs([(json_option, json_path)])
        check_outputs([(plot_option, plot_path)], [*inputs, (json_option, json_path)])
        record = read_record(json_path, campaign)
    else:
        check_outputs([(json_option, json_path), ("checkpoint", checkpoint_path(json_path)),
                       (plot_option, plot_path)], inputs)
        try:
            timing = (Progress(campaign.steps * campaign.starts, "step", bound=True,
                               warmup=True) if wanted(args) else None)
            record = calibrate(campaign, json_path=json_path, resume=args.resume, log=log,
                               progress=timing)
        except KeyboardInterrupt:
            kept = checkpoint_path(json_path)
            raise Interrupted(f"interrupted; {kept} keeps the last finished step: continue with "
                              "--resume" if kept.exists() else
                              "interrupted before the first step; nothing written") from None
    try:
        tmp = staged(plot_path, lambda tmp: plot_fit(Misfit(campaign), record, tmp))
    except KeyboardInterrupt:
        raise Interrupted(f"interrupted while drawing {plot_path}; the record {json_path} is "
                          "whole: redraw the plot with --plot-only") from None
    except ValueError as err:
        raise ValueError(f"{plot_path}: cannot draw the plot: {err}; the record {json_path} is "
                         "written: redraw with --plot-only") from None
    commit(tmp, plot_path)
    if args.plot_only:
        log(f"jaxflow calibrate: redrew {plot_path} from {json_path}")
        return 0
    for line in record["warnings"]:
        warn(line)
    shown = ", ".join(
        f"{n} = {v:.6g}" + (f" ± {record['uncertainty'][n]:.2g}"
                            if record["uncertainty"][n] is not None else " (unconstrained)")
        for n, v in record["parameters"].items())
    log(f"jaxflow calibrate: {shown}; misfit {record['misfit']:.6g} "
        f"(reduced chi2 {record['reduced_chi2']:.3g}), {record['steps']} steps, "
        f"converged: {record['converged']}; wrote {json_path} and {plot_path}")
    return 0


def run_profile(args, log):
    from jaxflow.calibrate import load_campaign
    from jaxflow.calibrate.profile import MAX_POINTS, plot_profiles, profile

    if not 3 <= args.points <= MAX_POINTS:  # before any work
        raise ValueError(f"--points = {args.points} must be an integer in [3, {MAX_POINTS}]")
    campaign = load_campaign(args.campaign)
    json_path, plot_path, json_option, plot_option = _record_paths(args, "_profile")
    check_outputs([(json_option, json_path), (plot_option, plot_path)],
                  _campaign_inputs(args, campaign))
    record = profile(campaign, args.points, log=lambda msg: print(msg, file=sys.stderr),
                     progress=log if wanted(args) else None)
    commit_all([(json_path, lambda tmp: _dump_json(record, tmp)),
                (plot_path, lambda tmp: plot_profiles(record, tmp))])
    shown = "; ".join(
        f"{n}: 68% [{_end(p['ci68'][0])}, {_end(p['ci68'][1])}], 95% [{_end(p['ci95'][0])}, "
        f"{_end(p['ci95'][1])}] {record['units'][n]}" for n, p in record["profiles"].items())
    log(f"jaxflow profile: {shown}; chi2_min {record['chi2_min']:.6g}; "
        f"{record['wall_time_s']:.0f} s; wrote {json_path} and {plot_path}")
    return 0


def run_sample(args, log):
    from jaxflow.calibrate.sample import require_blackjax

    require_blackjax()  # before any work
    from jaxflow.calibrate import load_campaign
    from jaxflow.calibrate.report import read_record
    from jaxflow.calibrate.sample import plot_corner, sample

    for option, value, low in (("--chains", args.chains, 1), ("--draws", args.draws, 4),
                               ("--warmup", args.warmup, 10)):
        if not low <= value <= 10**6:
            raise ValueError(f"{option} = {value} must be an integer in [{low}, 1000000]")
    if not 0 <= args.seed < 2**63:
        raise ValueError(f"--seed = {args.seed} must be an integer in [0, 2^63)")
    campaign = load_campaign(args.campaign)
    json_path, plot_path, json_option, plot_option = _record_paths(args, "_sample")
    inputs = _campaign_inputs(args, campaign)
    if args.from_fit is not None:
        inputs.append(("--from", args.from_fit))
    check_outputs([(json_option, json_path), (plot_option, plot_path)], inputs)
    fit = None
    if args.from_fit is not None:
        fit = read_record(args.from_fit, campaign, option="--from")
    record = sample(campaign, chains=args.chains, draws=args.draws, warmup=args.warmup,
                    seed=args.seed, fit=fit, log=lambda msg: print(msg, file=sys.stderr),
                    progress=log if wanted(args) else None, chain_method=args.chain_method)
    commit_all([(json_path, lambda tmp: _dump_json(record, tmp)),
                (plot_path, lambda tmp: plot_corner(record, tmp))])
    shown = "; ".join(
        f"{n}: {p['q50']:.4g} [{p['q05']:.4g}, {p['q95']:.4g}] {record['units'][n]} (R-hat "
        f"{p['rhat']:.3f}, ESS {p['ess_bulk']:.0f})" for n, p in record["parameters"].items())
    log(f"jaxflow sample: median [90%]: {shown}; {record['divergences']} divergences; "
        f"{record['wall_time_s']:.0f} s; wrote {json_path} and {plot_path}")
    return 0


def run_compare(args, log):
    from jaxflow.calibrate import load_campaign
    from jaxflow.calibrate.compare import compare, same_data, table

    if len(args.campaigns) < 2:
        raise ValueError("jaxflow compare needs at least two campaigns")
    campaigns = [load_campaign(path) for path in args.campaigns]
    same_data(campaigns)  # before any fit
    inputs = [("campaign", path) for path in args.campaigns]
    check_outputs(_outputs(args, "json"), inputs)
    record = compare(campaigns, log=log)
    if args.json is not None:
        commit(staged(args.json, lambda tmp: _dump_json(record, tmp)), args.json)
    print(table(record))
    log(f"jaxflow compare: {len(campaigns)} models fitted in {record['wall_time_s']:.0f} s"
        + (f"; wrote {args.json}" if args.json is not None else ""))
    return 0


def run_design(args, log):
    from jaxflow.calibrate import load_campaign
    from jaxflow.calibrate.design import design, load_candidates
    from jaxflow.calibrate.report import read_record

    campaign = load_campaign(args.campaign)
    candidates = load_candidates(args.candidates)
    if not 1 <= args.pick <= len(candidates):
        raise ValueError(f"--pick = {args.pick} must be an integer in [1, {len(candidates)}] "
                         "(the number of candidates)")
    inputs = [*_campaign_inputs(args, campaign), ("--candidates", args.candidates)]
    if args.from_fit is not None:
        inputs.append(("--from", args.from_fit))
    check_outputs(_outputs(args, "json"), inputs)
    fit = read_record(args.from_fit, campaign, option="--from") if args.from_fit else None
    record = design(campaign, candidates, pick=args.pick, fit=fit, log=log)
    commit(staged(args.json, lambda tmp: _dump_json(record, tmp)), args.json)
    for r in record["ranking"]:
        sd = ", ".join(f"{n} {v:.3g}" if v is not None else f"{n} none"
                       for n, v in r["predicted_sd"].items())
        print(f"{r['candidate']:<28} gain {r['gain']:8.3f}  predicted sd: {sd}")
    now = ", ".join(f"{n} {v:.3g}" if v is not None else f"{n} none"
                    for n, v in record["current_sd"].items())
    log(f"jaxflow design: sd now: {now}; greedy {args.pick}: "
        + ", ".join(r["candidate"] for r in record["greedy"]) + f"; wrote {args.json}")
    return 0


def _end(value):
    return "open" if value is None else f"{value:.4g}"


def run_figures(args, log):
    from jaxflow.figures import make_all, select

    names = select(args.only)  # checked before any work
    if args.out == "":
        raise ValueError("--out is empty; give a folder")
    out = os.path.abspath(args.out)
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"--out = {args.out!r} exists and is not a folder")
    try:
        os.makedirs(os.path.dirname(out), exist_ok=True)
        clean_stale(os.path.dirname(out))
        stage = tempfile.mkdtemp(prefix=staging_prefix("figures-"), dir=os.path.dirname(out))
    except OSError as err:
        raise ValueError(f"--out = {args.out!r}: cannot create it ({err.strerror})") from None
    start = time.perf_counter()
    try:
        results = make_all(stage, names, progress=log if wanted(args) else None)
        for record in results.values():
            record["png"] = os.path.join(out, os.path.basename(record["png"]))
        _dump_json({"source": "jaxflow figures: model curves recomputed; experimental values "
                    "are Table 1 stopping times only", **results,
                    "provenance": provenance()},
                   os.path.join(stage, "figures.json"))
        os.makedirs(out, exist_ok=True)
        for name in os.listdir(stage):
            os.replace(os.path.join(stage, name), os.path.join(out, name))
    except OSError as err:  # disk full, permissions: nothing is moved into --out
        raise ValueError(f"--out = {args.out!r}: cannot write the figures "
                         f"({err.strerror or err})") from None
    finally:
        for name in os.listdir(stage):
            os.unlink(os.path.join(stage, name))
        os.rmdir(stage)
    log(f"jaxflow figures: wrote {len(results)} figures and figures.json to {out} "
        f"in {time.perf_counter() - start:.0f} s")
    return 0


def run_bench(args, log):
    from jaxflow import bench

    check_outputs(_outputs(args, "json"))
    record = bench.run(quick=args.quick, log=log)
    record["provenance"] = provenance()
    f, g = record["forward"], record["gradient"]
    c = (f"C {f['c_ms']:.1f} ms, JAX/C = {f['ratio_vs_c']:.2f}" if f["c_ms"] is not None
         else f"C: {f['c_compiler']}")
    log(f"jaxflow bench: forward JAX {f['jax_ms']:.1f} ms, {c}, NumPy {f['numpy_ms']:.0f} ms; "
        f"value_and_grad / value = {g['ratio_value_and_grad_vs_value']:.2f}; batch of "
        f"{record['batch']['size']}: {record['batch']['per_simulation_ms']:.1f} ms per run")
    if args.json is not None:
        commit(staged(args.json, lambda tmp: _dump_json(record, tmp)), args.json)
        log(f"jaxflow bench: wrote {args.json}")
    else:
        print(json.dumps(record, indent=1, allow_nan=False))
    return 0


CACHE_ENV = "JAXFLOW_CACHE_DIR"  # a folder for compiled programs, or "off"


def compilation_cache():
    """Keep compiled programs between runs (JAX's persistent compilation cache), so that a second
    run of the same command compiles nothing: in $JAXFLOW_CACHE_DIR, else in the user's cache
    folder ($XDG_CACHE_HOME or ~/.cache, then jaxflow/xla); JAXFLOW_CACHE_DIR=off disables it. A
    cache folder JAX was already given (JAX_COMPILATION_CACHE_DIR) is left as it is.

    A process writes its programs to a folder of its own (``.run-<pid>`` inside the cache folder,
    holding links to the programs kept so far), and they join the kept ones, each by an atomic
    rename, only when the process ends normally. A process that dies (jaxlib has aborted while
    serialising a program: docs/warm_start.md), or two processes writing the same program at
    once, leave nothing half-written or suspect for the next run."""
    import jax

    folder = os.environ.get(CACHE_ENV)
    if folder is None and os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    if folder == "off":
        return None
    if folder is None:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"),
                                                                 ".cache")
        folder = os.path.join(base, "jaxflow", "xla")
    own = os.path.join(folder, f"{RUN_PREFIX}{os.getpid()}")
    if jax.config.jax_compilation_cache_dir == own:
        return folder  # a second command in this process
    try:
        os.makedirs(folder, exist_ok=True)
        _clear_dead_runs(folder)
        shutil.rmtree(own, ignore_errors=True)  # left by a dead process of the same pid
        os.makedirs(own)
        for entry in os.scandir(folder):
            if entry.is_file():
                os.link(entry.path, os.path.join(own, entry.name))
    except OSError:  # an unusable cache folder only costs compilation time
        shutil.rmtree(own, ignore_errors=True)
        return None
    atexit.register(_keep_programs, own, folder)
    jax.config.update("jax_compilation_cache_dir", own)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)
    # JAX would otherwise put GPU tuning caches inside the cache folder and the folder's path
    # into every program's key, so that no run would find another's programs (JAX releases
    # without the option have no such caches either)
    try:
        jax.config.update("jax_persistent_cache_enable_xla_caches", "none")
    except AttributeError:
        pass
    return folder


RUN_PREFIX = ".run-"  # a process's own cache folder: .run-<pid>


def _keep_programs(own, folder):
    """At a normal exit: this process's new programs join the kept ones (atomic renames); a
    folder gone or unwritable meanwhile only costs the next run its compilation."""
    try:
        for entry in os.scandir(own):
            target = os.path.join(folder, entry.name)
            if not os.path.exists(target):
                os.replace(entry.path, target)
    except OSError:
        pass
    shutil.rmtree(own, ignore_errors=True)


def _clear_dead_runs(folder):
    """Remove the own folders of processes that died before keeping their programs (POSIX only:
    elsewhere os.kill(pid, 0) would signal the process, not probe it)."""
    if os.name != "posix":
        return
    for entry in os.scandir(folder):
        if entry.is_dir() and entry.name.startswith(RUN_PREFIX):
            pid = entry.name[len(RUN_PREFIX):]
            if pid.isdigit() and not _alive(int(pid)):
                shutil.rmtree(entry.path, ignore_errors=True)


def _alive(pid):
    try:
        os.kill(pid, 0)  # signal 0: a probe
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        pass
    return True


def main(argv=None):
    """The command line; it computes with JAX's 64-bit types on throughout (float64 default)."""
    import jax

    with jax.enable_x64(True):
        return _main(argv)


def _main(argv):
    args = build_parser().parse_args(argv)
    # the options typed (before their '=' if any), to say which of them a run ignores
    args.given = {a.split("=")[0] for a in (sys.argv[1:] if argv is None else argv)
                  if str(a).startswith("--")}
    log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    compilation_cache()
    try:
        if args.command == "figures":
            return run_figures(args, log)
        if args.command == "calibrate":
            return run_calibrate(args, log)
        if args.command == "profile":
            return run_profile(args, log)
        if args.command == "compare":
            return run_compare(args, log)
        if args.command == "design":
            return run_design(args, log)
        if args.command == "sample":
            return run_sample(args, log)
        if args.command == "bench":
            return run_bench(args, log)
        return run_simulate(args, log)
    except ValueError as err:
        print(f"jaxflow {args.command}: error: {readable(err)}", file=sys.stderr)
        return 2
    except ARITHMETIC as err:  # see ARITHMETIC: an input the planner cannot compute with
        print(f"jaxflow {args.command}: error: the inputs are beyond what jaxflow can compute "
              f"({type(err).__name__}: {one_line(err)}); check h, b0, nz and courant",
              file=sys.stderr)
        return 2
    except (KeyboardInterrupt, Interrupted) as err:  # Ctrl-C: one line, exit 128 + SIGINT
        message = str(err) if isinstance(err, Interrupted) else "interrupted; nothing written"
        print(f"jaxflow {args.command}: {one_line(message)}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
