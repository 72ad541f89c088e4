"""Campaigns: which data set, which rheology, which parameters are free (see calibration/README)."""

from __future__ import annotations

import dataclasses
import os
import pathlib
import re

from jaxflow.calibrate.data import check_scene, load_dataset
from jaxflow.calibrate.tomlcheck import Located, finite_number, show
from jaxflow.parameters import Parameter
from jaxflow.rheology import RHEOLOGIES
from jaxflow.sources import OPTIONAL_TERMS
from jaxflow.timegrid import MAX_IMPLICIT_COURANT, PRESETS

#: delta, the scene's friction angle (mu_s = tan delta, eq. 14): fitted with every rheology.
DELTA = Parameter("delta_deg", "delta", "deg", 26.0, (0.0, 90.0), "friction angle",
                  low_open=True, high_open=True, worst="low")
#: The parameters a campaign may free, by rheology, from the families' metadata.
PARAMETERS = {
    name: {p.name: p for p in (*cls.parameters[:1], DELTA,
                               *(q for term in OPTIONAL_TERMS for q in term.parameters))}
    for name, cls in RHEOLOGIES.items() if name != "inviscid"}
FREE = {name: tuple(table) for name, table in PARAMETERS.items()}
ALL_PARAMETERS = {n: p for table in PARAMETERS.values() for n, p in table.items()}
UNITS = {p.name: p.unit for table in PARAMETERS.values() for p in table.values()}
DEFAULT_DELTA_DEG = DELTA.default
# scene inputs that only one rheology reads: fixing them under the other one would be ignored
RHEOLOGY_ONLY = {p.name: name for name, cls in RHEOLOGIES.items() for p in cls.parameters}
#: mu(I) needs mu2 > delta (eq. 42); the fit keeps mu2 >= delta + this [deg], a sliver far below
#: what data resolve (the mu(I) twin's sigma of mu2 is 0.012 deg) that keeps tan(mu2) - tan(delta)
#: 1.7e-5 or more, above the round-off of the tangents by eleven orders
MU2_GAP_DEG = 1e-3
MAX_WINDOW_CELLS = 50.0  # interface_window: half-width in cells of interface travel, at most
# interface_window by default: 1.5 cells of travel where the source is friction alone (eq. 14),
# whose windows take b of the momentum balance of the steps with widths chosen by the model's
# own b(t) (observables.WindowedInterface, travel): they remove the cell-crossing wiggle from
# the misfit's derivative (d b(0.3 s)/d nu 0.04% from the smooth reference at nz = 200, against
# 8% for b at the data times: docs/derivatives.md) and most of the grid's bias on the twins
# (docs/twin_coverage.md). With a front or side walls the windows average the reconstructed b
# with widths from the data's own speed and curvature, which sparse or raw series do not
# resolve (wpd_twin fitted at chi2/dof 49 with such widths); there the default is 0, b at the
# data times. With the model's widths wpd_twin fits at chi2/dof 0.73 and a noiseless four-point
# series (nz = 40) at chi2 1.8e-4.
DEFAULT_WINDOW_CELLS = 1.5
MESSAGE = 330  # characters at most of a planning error quoted after the campaign's file and line


@dataclasses.dataclass(frozen=True)
class FreeParameter:
    name: str
    initial: float
    low: float
    high: float
    meta: Parameter = None
    #: ("uniform",): uniform in the fitted variable (log-uniform for nu); ("normal", mean, sd):
    #: a Gaussian in physical units; both truncated to the bounds (jaxflow sample)
    prior: tuple = ("uniform",)

    @property
    def record(self):
        """The parameter's metadata (from the families when not given)."""
        return self.meta if self.meta is not None else ALL_PARAMETERS[self.name]

    @property
    def log_scale(self):
        """Parameters that span decades (nu) are optimised in log space."""
        return self.record.log

    @property
    def worst(self):
        """The bound at which a run needs the most steps (:class:`Parameter`)."""
        return self.record.worst


@dataclasses.dataclass(frozen=True)
class Campaign:
    path: str
    dataset: object
    rheology: str
    scheme: str
    nz: int
    courant: float
    free: tuple
    fixed: dict
    steps: int
    tolerance: float
    stepping: str = "explicit"
    starts: int = 1
    seed: int = 0
    interface_window: float = DEFAULT_WINDOW_CELLS
    grid_check: bool = False

    @property
    def names(self):
        return tuple(p.name for p in self.free)


def load_campaign(path) -> Campaign:
    """Read and validate a campaign TOML; raise ValueError naming the file and line."""
    toml = Located(path)
    doc = toml.data
    toml.check_keys(doc, ("campaign", "parameters", "fixed", "optimizer"), "the campaign file")
    head = doc.get("campaign")
    if not isinstance(head, dict):
        toml.fail("campaign", "the campaign file needs a [campaign] table")
    toml.check_keys(head, ("dataset", "rheology", "scheme", "preset", "nz", "courant", "stepping",
                           "interface_window", "description"), "[campaign]")
    if not isinstance(head.get("dataset"), str):
        toml.fail("campaign", "[campaign] needs 'dataset', the data set folder (relative to "
                  "this file)")
    # abspath, not resolve(): no system call, so a NUL or a symlink loop in the path reaches
    # load_dataset as a folder that is not found (resolve() raised ValueError or RuntimeError)
    folder = pathlib.Path(os.path.abspath(pathlib.Path(path).parent / head["dataset"]))
    try:
        dataset = load_dataset(folder)
    except ValueError as err:
        name = head["dataset"]
        shown = f"'{name}'" if name.isprintable() else repr(name)
        raise ValueError(f"{toml.where('dataset')}: data set {shown}: {err}") from None
    rheology = head.get("rheology", "constant")
    if not isinstance(rheology, str) or rheology not in FREE:
        toml.fail("rheology", f"rheology = {show(rheology)} is not one of: {', '.join(FREE)}")
    scheme = head.get("scheme", "projection")
    if scheme != "projection":
        toml.fail("scheme", f"scheme = {show(scheme)}: calibration needs gradients, which only "
                  "the projection scheme gives (the moving-interface scheme is a reference)")
    preset = head.get("preset", "default")
    if not isinstance(preset, str) or preset not in PRESETS:
        toml.fail("preset", f"preset = {show(preset)} is not one of: {', '.join(PRESETS)}")
    stepping = head.get("stepping", PRESETS[preset]["stepping"])
    if stepping not in ("explicit", "implicit"):
        toml.fail("stepping", f"stepping = {show(stepping)} is not one of: explicit, implicit")
    if stepping == "implicit" and rheology != "constant":
        toml.fail("stepping", "stepping = 'implicit' supports rheology 'constant' only")
    nz = head.get("nz", PRESETS[preset]["nz"])
    if isinstance(nz, bool) or not isinstance(nz, int) or not 4 <= nz <= 100_000:
        toml.fail("nz", f"nz = {show(nz)} must be an integer in [4, 100000]")
    courant = toml.number(head, "courant", "[campaign]", 0.0,
                          1.0 if stepping == "explicit" else MAX_IMPLICIT_COURANT,
                          required=False, default=PRESETS[preset]["courant"], low_open=True)

    # b(t) data compared with b averaged over a time window of this many cells of interface
    # travel each side (observables.WindowedInterface); 0: b at the data times
    window = toml.number(head, "interface_window", "[campaign]", 0.0, MAX_WINDOW_CELLS,
                         required=False, default=None)

    params = toml.table(doc, "parameters", "the campaign file")
    if not params:
        toml.fail("parameters", "[parameters] must name at least one free parameter")
    toml.check_keys(params, FREE[rheology], f"[parameters] (rheology {rheology})")
    fixed = dict(toml.table(doc, "fixed", "the campaign file"))
    h = check_scene(toml, fixed, "[fixed]", base=dataset.scene)
    for key in fixed:
        if RHEOLOGY_ONLY.get(key, rheology) != rheology:
            toml.fail(key, f"{key} in [fixed] does not apply to rheology {rheology} (it is read "
                      f"by rheology {RHEOLOGY_ONLY[key]} only); remove it",
                      (toml.line_of("fixed") or 1) - 1)
    if "h" in fixed:
        _check_data_below(toml, dataset, h)
    free = []
    for name, spec in params.items():
        line = toml.line_of(name) or 1  # 1-based; searches below start at that line
        if not isinstance(spec, dict):
            toml.fail(name, f"{name} must be {{ initial = ..., bounds = [low, high] }}")
        toml.check_keys(spec, ("initial", "bounds", "prior"), f"parameter {name}", line - 1)
        bounds = spec.get("bounds")
        values = ([finite_number(v) for v in bounds]
                  if isinstance(bounds, list) and len(bounds) == 2 else [None])
        if None in values:
            toml.fail(name, f"{name}: bounds = {show(bounds)} must be [low, high], two finite "
                      "numbers")
        low, high = values
        if not low < high:
            toml.fail(name, f"{name}: bounds [{low:g}, {high:g}] must have low < high")
        meta = PARAMETERS[rheology][name]
        if meta.log and low <= 0.0:
            toml.fail(name, f"{name}: lower bound {low:g} must be > 0 {meta.unit} (it is fitted "
                      "in log space)")
        valid_lo, valid_hi = meta.bounds
        if not ((low > valid_lo if meta.low_open or meta.log else low >= valid_lo)
                and (high < valid_hi if meta.high_open else high <= valid_hi)):
            toml.fail(name, f"{name}: bounds [{low:g}, {high:g}] must lie in {meta.interval()}")
        initial = toml.number(spec, "initial", f"parameter {name}", after=line - 1)
        if not low < initial < high:
            toml.fail(name, f"{name}: initial = {initial:g} {UNITS[name]} is not strictly "
                      f"inside its bounds [{low:g}, {high:g}]")
        if name in fixed:  # reported at the [fixed] line
            toml.fail(name, f"{name} is both free ([parameters]) and fixed ([fixed])",
                      (toml.line_of("fixed") or 1) - 1)
        prior = _prior(toml, name, spec.get("prior", "uniform"), low, high, meta.unit)
        free.append(FreeParameter(name, initial, low, high, meta, prior))

    optimizer = toml.table(doc, "optimizer", "the campaign file")
    toml.check_keys(optimizer, ("steps", "tolerance", "starts", "seed", "grid_check"),
                    "[optimizer]")
    steps = optimizer.get("steps", 100)
    if isinstance(steps, bool) or not isinstance(steps, int) or not 0 <= steps <= 100_000:
        toml.fail("steps", f"steps = {show(steps)} must be an integer in [0, 100000]")
    tolerance = toml.number(optimizer, "tolerance", "[optimizer]", 0.0, 1.0, required=False,
                            default=1e-9, low_open=True)
    starts = optimizer.get("starts", 1)
    if isinstance(starts, bool) or not isinstance(starts, int) or not 1 <= starts <= 1000:
        toml.fail("starts", f"starts = {show(starts)} must be an integer in [1, 1000]")
    seed = optimizer.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
        toml.fail("seed", f"seed = {show(seed)} must be an integer in [0, 2^63)")
    # after the fit, how far its best point moves on a grid twice as fine (fit.grid_check)
    grid_check = optimizer.get("grid_check", False)
    if not isinstance(grid_check, bool):
        toml.fail("grid_check", f"grid_check = {show(grid_check)} must be true or false")
    if grid_check and 2 * nz > 100_000:
        toml.fail("grid_check", f"grid_check = true needs nz <= 50000 (it refits at 2 nz); "
                  f"nz = {nz}")

    if window is None:  # the default: windows where the source is friction alone
        mentioned = {*params, *fixed, *dataset.scene}
        terms = any(p.name in mentioned for cls in OPTIONAL_TERMS for p in cls.parameters)
        window = 0.0 if terms else DEFAULT_WINDOW_CELLS
    campaign = Campaign(path=str(path), dataset=dataset, rheology=rheology, scheme=scheme,
                        nz=nz, courant=courant, free=tuple(free), fixed=fixed, steps=steps,
                        tolerance=tolerance, stepping=stepping, starts=starts, seed=seed,
                        interface_window=float(window), grid_check=grid_check)
    _check_friction(toml, campaign)
    _check_plans(toml, campaign)
    return campaign


def _prior(toml, name, spec, low, high, unit):
    """("uniform",) or ("normal", mean, sd) from a parameter's ``prior`` (jaxflow sample)."""
    if spec == "uniform":
        return ("uniform",)
    pair = spec.get("normal") if isinstance(spec, dict) and list(spec) == ["normal"] else None
    values = ([finite_number(v) for v in pair] if isinstance(pair, list) and len(pair) == 2
              else [None])
    if None in values:
        toml.fail(name, f"{name}: prior = {show(spec)} must be \"uniform\" or "
                  "{ normal = [mean, sd] } (two finite numbers, physical units)")
    mean, sd = values
    if not sd > 0.0:
        toml.fail(name, f"{name}: prior normal sd = {sd:g} {unit} must be > 0")
    if not low <= mean <= high:
        toml.fail(name, f"{name}: prior normal mean = {mean:g} {unit} must lie within its "
                  f"bounds [{low:g}, {high:g}]")
    return ("normal", mean, sd)


def _check_data_below(toml, dataset, h):
    """Every observed b and Z lies in the layer: 0 <= b, Z <= h (a [fixed] h may be lower than
    the data set's, which the data were checked against)."""
    for kind, observations, column in (("b", dataset.interface, "b"),
                                       ("Z", dataset.velocity, "Z")):
        for o in observations:
            top = float(getattr(o, column).max())
            if top > h:
                toml.fail("h", f"h = {h:g} m in [fixed] is below the data: {o.file} has "
                          f"{kind} = {top:g} m; every b and Z must be <= h",
                          (toml.line_of("fixed") or 1) - 1)


def _one_slope(campaign, theta, stops=True, **settings):
    d = campaign.dataset
    dataset = dataclasses.replace(
        d, interface=tuple(o for o in d.interface if o.theta_deg == theta),
        velocity=tuple(o for o in d.velocity if o.theta_deg == theta),
        stopping_time=tuple(o for o in d.stopping_time if o.theta_deg == theta) if stops else ())
    return dataclasses.replace(campaign, dataset=dataset, **settings)


def _plans(campaign):
    """None if every run of ``campaign`` can be planned, else the error."""
    from jaxflow.calibrate.model import Misfit

    try:
        Misfit(campaign)
    except (ValueError, ArithmeticError) as err:
        return err
    return None


def _check_plans(toml, campaign):
    """Plan the run of each slope now (planning compiles nothing): a campaign that the solver
    cannot run fails here, at the line of the likeliest cause, not later without a file name."""
    for theta in campaign.dataset.slopes:
        err = _plans(_one_slope(campaign, theta))
        if err is not None:
            key, hint = _planning_cause(campaign, theta, err)
            toml.fail(key, f"theta = {theta:g} deg: {_readable(err, hint)}")


def _planning_cause(campaign, theta, err):
    """(key of the campaign whose line is shown, advice) for a planning error at ``theta``."""
    message = str(err)
    if "time steps" in message:  # more steps than allowed: find the setting that avoids it
        preset = PRESETS["default"]
        if campaign.courant < preset["courant"] and _plans(
                _one_slope(campaign, theta, courant=preset["courant"])) is None:
            return "courant", f"raise courant (the default preset's is {preset['courant']:g})"
        if campaign.nz > preset["nz"] and _plans(
                _one_slope(campaign, theta, nz=preset["nz"])) is None:
            return "nz", "use fewer cells (nz)"
        if any(o.theta_deg == theta for o in campaign.dataset.stopping_time) and _plans(
                _one_slope(campaign, theta, stops=False)) is None:
            return "delta_deg", ("the run lasts until the layer stops at the slowest corner of "
                                 "the bounds: raise delta_deg's lower bound or use fewer cells "
                                 "(nz)")
        last = max([0.0, *(float(o.t[-1]) for o in campaign.dataset.interface
                           if o.theta_deg == theta),
                    *(o.time for o in campaign.dataset.velocity if o.theta_deg == theta)])
        return "dataset", (f"the run must reach the last observation, t = {last:g} s: use fewer "
                           "cells (nz) or lower the viscosity's upper bound")
    for key in ("courant", "nz", *sorted(campaign.fixed), "h", "b0", "initial_profile"):
        if re.search(rf"\b{re.escape(key)} =", message):
            return key if key in ("courant", "nz") or key in campaign.fixed else "dataset", ""
    return "campaign", ""


def _readable(err, hint):
    """One short line: huge integers as 1.7e+299, advice meant for a t_end (which campaigns do
    not have) replaced by ``hint``, at most about MESSAGE characters."""
    text = " ".join(str(err).split())
    if isinstance(err, ArithmeticError):
        text = f"planning failed ({type(err).__name__}: {text})"
    text = re.sub(r"\d{10,}", lambda m: f"{float(m.group()):.3g}", text)
    if hint:
        text = re.sub(r"[:;] use fewer cells or a shorter (t_end|run)$", "", text).replace(
            "t_end", "t")
    room = max(MESSAGE - len(hint), 80)
    text = text if len(text) <= room else text[:room - 3] + "..."
    return f"{text}; {hint}" if hint else text


def _check_friction(toml, c):
    """A static layer needs theta < delta at every slope (eq. 11), and mu(I) needs mu2 > mu_s
    (eq. 42): the bounds of delta and mu2 are independent, the fit excludes the points with
    mu2 <= delta + MU2_GAP_DEG (:class:`~jaxflow.calibrate.model.Misfit`), and here the box must
    hold some valid point and the initial values must be one."""
    steepest = max(c.dataset.slopes)
    free = {p.name: p for p in c.free}
    if "delta_deg" in free:
        low = free["delta_deg"].low
        if low <= steepest:
            toml.fail("delta_deg", f"delta_deg: lower bound {low:g} deg is at or below the data "
                      f"set's steepest slope {steepest:g} deg; a static layer needs delta > theta "
                      f"(eq. 11): valid range ({steepest:g}, 90) deg")
    else:
        delta = _fixed(c, "delta_deg", DEFAULT_DELTA_DEG)
        if delta <= steepest:
            toml.fail("delta_deg", f"delta_deg = {delta:g} deg is at or below the data set's "
                      f"steepest slope {steepest:g} deg (eq. 11): valid range ({steepest:g}, 90) "
                      "deg")
    if c.rheology != "mu-i":
        return
    delta, mu2 = free.get("delta_deg"), free.get("mu2_deg")
    delta_low = delta.low if delta else _fixed(c, "delta_deg", DEFAULT_DELTA_DEG)
    delta_initial = delta.initial if delta else delta_low
    mu2_high = mu2.high if mu2 else _fixed(c, "mu2_deg", 28.0)
    mu2_initial = mu2.initial if mu2 else mu2_high
    key = "mu2_deg" if mu2 or not delta else "delta_deg"
    if mu2_high <= delta_low + MU2_GAP_DEG:
        top = "upper bound " if mu2 else "= "
        bottom = "'s lower bound " if delta else " = "
        toml.fail(key, f"mu2_deg {top}{mu2_high:g} deg must exceed delta_deg{bottom}"
                  f"{delta_low:g} deg: mu(I) needs mu2 > mu_s (eq. 42)")
    if mu2_initial <= delta_initial + MU2_GAP_DEG:
        toml.fail(key, f"initial mu2_deg {mu2_initial:g} deg must exceed delta_deg "
                  f"{delta_initial:g} deg: mu(I) needs mu2 > mu_s (eq. 42)")


def _fixed(c, name, default):
    return float(c.fixed.get(name, c.dataset.scene.get(name, default)))
