"""Model comparison: several campaigns on one data set, each fitted, side by side.

For each campaign (a model: a rheology, the parameters it frees and fixes), the fit's chi2 (the
misfit at its best point), k free parameters, n observations, the degrees of freedom n - k and

    AIC = chi2 + 2 k,    BIC = chi2 + k ln n,

the information criteria of Gaussian errors with known sigmas (-2 log L = chi2 up to a constant
shared by every model on the same data). Lower is better; differences, not values, matter: a
difference of 2 or less says little, above 10 much (the usual reading of both). With n as small
as Table 1's three stopping times, BIC's ln n = 1.1 penalises a parameter less than AIC's 2, and
neither is more than a rule of thumb: the record says n next to them.
"""

from __future__ import annotations

import math
import pathlib
import time

from jaxflow._numerics import x64
from jaxflow._provenance import provenance, sha256


def same_data(campaigns):
    """Raise a one-line ValueError unless every campaign reads the same data set (the same
    folder's files, compared by sha256)."""
    def key(c):
        return (c.dataset.name, tuple(sorted(sha256(f) for f in getattr(c.dataset, "files", ()))))
    first = key(campaigns[0])
    for c in campaigns[1:]:
        if key(c) != first:
            raise ValueError(f"{c.path}: data set {c.dataset.name!r} is not the data set of "
                             f"{campaigns[0].path} ({campaigns[0].dataset.name!r}): models are "
                             "compared on one data set")


@x64
def compare(campaigns, *, log=None):
    """Fit each campaign and return the JSON-ready comparison (module docstring), models in the
    order given, ``best`` naming the lowest AIC and the lowest BIC."""
    from jaxflow.calibrate.fit import calibrate

    if len(campaigns) < 2:
        raise ValueError("jaxflow compare needs at least two campaigns")
    same_data(campaigns)
    start = time.perf_counter()
    models = []
    for c in campaigns:
        fit = calibrate(c, log=log)
        n, k = c.dataset.n_observations, len(c.free)
        chi2 = fit["misfit"]
        models.append({
            "campaign": str(c.path), "name": pathlib.Path(c.path).stem, "rheology": c.rheology,
            "free": list(c.names), "fixed": dict(c.fixed), "parameters": fit["parameters"],
            "uncertainty": fit["uncertainty"], "chi2": chi2, "k": k, "n": n, "dof": n - k,
            "reduced_chi2": chi2 / (n - k) if n > k else None,
            "aic": chi2 + 2 * k, "bic": chi2 + k * math.log(n),
            "converged": fit["converged"], "warnings": fit["warnings"]})
    for crit in ("aic", "bic"):
        low = min(m[crit] for m in models)
        for m in models:
            m[f"delta_{crit}"] = m[crit] - low
    return {"dataset": campaigns[0].dataset.name, "models": models,
            "best": {crit: min(models, key=lambda m: m[crit])["name"] for crit in ("aic", "bic")},
            "definition": "AIC = chi2 + 2k, BIC = chi2 + k ln n (Gaussian errors, known sigmas); "
                          "lower is better",
            "wall_time_s": time.perf_counter() - start,
            "provenance": provenance([*(c.path for c in campaigns),
                                      *getattr(campaigns[0].dataset, "files", ())])}


def table(record):
    """The comparison as a fixed-width text table, one model a row."""
    head = f"{'model':<24} {'rheology':<9} {'k':>2} {'n':>4} {'dof':>4} {'chi2':>10} " \
           f"{'AIC':>9} {'dAIC':>7} {'BIC':>9} {'dBIC':>7}  free"
    rows = [head, "-" * len(head)]
    for m in record["models"]:
        rows.append(f"{m['name'][:24]:<24} {m['rheology']:<9} {m['k']:>2} {m['n']:>4} "
                    f"{m['dof']:>4} {m['chi2']:>10.4g} {m['aic']:>9.4g} {m['delta_aic']:>7.3g} "
                    f"{m['bic']:>9.4g} {m['delta_bic']:>7.3g}  " + ", ".join(
                        f"{n} = {v:.4g}" for n, v in m["parameters"].items()))
    rows.append(f"lowest AIC: {record['best']['aic']}; lowest BIC: {record['best']['bic']}")
    return "\n".join(rows)
