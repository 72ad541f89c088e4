"""What a fit can and cannot say: one-line warnings on a fit record (calibration/README.md).

Each threshold is named here with its reason. The warnings go into the record (``warnings``) and
``jaxflow calibrate`` prints them on stderr.
"""

from __future__ import annotations

import math

import numpy as np

from jaxflow.calibrate.campaign import MU2_GAP_DEG

# A reduced chi-square above this says the model or the sigmas do not account for the data:
# for Gaussian errors with the stated sigmas, P(chi2 / dof > 4) is 0.046 with one degree of
# freedom, 0.018 with two, 2e-5 with ten, and smaller with more.
REDUCED_CHI2_LIMIT = 4.0
# |correlation| above this: the Gauss-Newton ellipse is more than 6 times longer than wide
# (sqrt((1 + 0.95) / (1 - 0.95)) = 6.2), so the data pin a combination of the two, not each one.
CORRELATION_LIMIT = 0.95
# a parameter within this fraction of its range (fitted variables: log for nu) of a bound is on it
NEAR_BOUND = 1e-3
# another minimum whose misfit exceeds the best by less than this fits as well (delta chi2 = 1,
# the 68% level of one parameter)
EQUALLY_GOOD = 1.0
# the best fit moves by more than this many sd on a grid twice as fine ([optimizer] grid_check):
# half an sd changes the 68% interval's coverage from 68% to 62%, one sd to 48%
GRID_SHIFT_LIMIT = 0.5


def diagnose(misfit, record, se, dof):
    """{warnings, uncertainty_scaled, uncertainty_meaningful} for a fit ``record`` (whose
    parameters, misfit, converged, correlation, best, final and starts are set)."""
    names = misfit.names
    out = []
    if not record["converged"]:
        out.append(f"the fit did not converge in {record['steps']} steps ([optimizer] steps = "
                   f"{misfit.campaign.steps}): the error bars are not meaningful")
    best, final = record["best"], record["final"]
    if best["step"] != final["step"]:
        out.append(f"the optimiser's last point (step {final['step']}, misfit "
                   f"{final['misfit']:.6g}) is worse than the best point visited (step "
                   f"{best['step']}, misfit {best['misfit']:.6g}): the best is reported")
    out += _on_bounds(misfit, record["parameters"])
    chi2 = record["reduced_chi2"]
    scaled = None
    if chi2 > REDUCED_CHI2_LIMIT:
        out.append(f"reduced chi2 = {chi2:.3g} > {REDUCED_CHI2_LIMIT:g} ({dof} degrees of "
                   "freedom): the model or the sigmas do not account for the data; "
                   "uncertainty_scaled gives the errors times sqrt(chi2/dof)")
        if se is not None:
            scaled = dict(zip(names, (np.asarray(se) * math.sqrt(chi2)).tolist(), strict=True))
    corr = record["correlation"]
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if corr is not None and abs(corr[i][j]) > CORRELATION_LIMIT:
                out.append(f"the data determine only a combination of {names[i]} and "
                           f"{names[j]} (correlation {corr[i][j]:+.3f}): their separate error "
                           "bars overstate what is known; see jaxflow profile")
    if record["unconstrained_direction"] is not None:
        shown = " + ".join(f"{c:.3g} {n}" for c, n in
                           zip(record["unconstrained_direction"], names, strict=True))
        out.append(f"the data do not constrain the combination {shown} (J^T J is singular): "
                   "no error bars")
    others = [m for m in record["starts"][1:]
              if m["misfit"] - record["starts"][0]["misfit"] < EQUALLY_GOOD]
    if others:
        out.append(f"{sum(m['count'] for m in others)} start(s) ended at {len(others)} other "
                   f"point(s) within delta chi2 < {EQUALLY_GOOD:g} of the best: the data do not "
                   "single out one point; see jaxflow profile")
    check = record.get("grid_check")
    moved = {n: v for n, v in ((check or {}).get("shift_in_sd") or {}).items()
             if abs(v) > GRID_SHIFT_LIMIT}
    if moved:
        shown = ", ".join(f"{n} by {v:+.2g} sd" for n, v in moved.items())
        out.append(f"at nz = {check['nz']} the best fit moves {shown}: the grid (nz = "
                   f"{misfit.campaign.nz}), not the data, limits the estimate; refit at a finer "
                   "nz before trusting the error bars")
    return {"warnings": out, "uncertainty_scaled": scaled,
            "uncertainty_meaningful": bool(record["converged"] and se is not None)}


def _on_bounds(misfit, parameters):
    values = [parameters[n] for n in misfit.names]
    u = misfit.fractions(values)
    free = misfit.campaign.free
    out = []
    for k, (p, v) in enumerate(zip(free, values, strict=True)):
        if NEAR_BOUND <= u[k] <= 1.0 - NEAR_BOUND:
            continue
        side = "lower" if u[k] < 0.5 else "upper"
        limit = float(misfit.low[k] if side == "lower" else misfit.high[k])
        if misfit.coupled is not None and side == "lower" and k == misfit.coupled[1]:
            limit = max(limit, parameters["delta_deg"] + MU2_GAP_DEG)
        if misfit.coupled is not None and side == "upper" and k == misfit.coupled[0]:
            limit = min(limit, parameters["mu2_deg"] - MU2_GAP_DEG)
        box = p.low if side == "lower" else p.high
        what = (f"bound {box:g} {p.record.unit}" if limit == box else
                f"limit {limit:.6g} {p.record.unit} (mu2 > delta + {MU2_GAP_DEG:g} deg, eq. 42)")
        out.append(f"{p.name} = {v:.6g} {p.record.unit} is on its {side} {what} (within "
                   f"{NEAR_BOUND:.1%} of its range): the best fit may lie beyond it; widen the "
                   "bounds unless they are physical limits")
    return out
