"""What to measure next: candidate observations ranked by how much they would tell.

At the best fit p*, the Fisher information of the campaign's data is F = J^T J, J the Jacobian of
the weighted residuals with respect to the physical parameters (forward mode, as the fit's
Gauss-Newton covariance F^-1). A candidate observation c, not yet made, adds J_c^T J_c, its rows
computed the same way at p* (the model's values there stand for the data: the Jacobian does not
depend on them). Its D-optimal gain is

    gain(c) = log det(F + J_c^T J_c) - log det F,

twice the log of the factor by which the confidence ellipsoid's volume shrinks, and its
predicted standard deviations are sqrt(diag((F + J_c^T J_c)^-1)): linearised, exact for a linear
model with Gaussian errors of the stated sigmas. The greedy pick of k adds the best candidate to
F, ranks the others against the new F, and so on.

Candidates (TOML, a contract): ``[[candidate]]`` tables with ``name``, ``kind`` = "interface" |
"velocity" | "stopping_time", ``theta_deg``, ``sigma`` (m, m/s, s), and ``times = [...]`` [s]
(interface) or ``time`` [s] + ``depths = [...]`` [m] (velocity).
"""

from __future__ import annotations

import dataclasses
import time

import jax.numpy as jnp
import numpy as np

from jaxflow._numerics import x64
from jaxflow._provenance import provenance
from jaxflow.calibrate.data import (
    InterfaceObservation,
    StoppingTimeObservation,
    VelocityObservation,
)
from jaxflow.calibrate.tomlcheck import Located, finite_number, show
from jaxflow.observables import WindowedInterface

KINDS = ("interface", "velocity", "stopping_time")


@dataclasses.dataclass(frozen=True)
class Candidate:
    name: str
    kind: str
    theta_deg: float
    sigma: float
    times: tuple = ()
    time: float | None = None
    depths: tuple = ()

    def observation(self):
        """The observation it would be, with zeros for the data (the Jacobian ignores them)."""
        if self.kind == "interface":
            t = np.asarray(self.times, float)
            return InterfaceObservation(self.theta_deg, t, np.zeros_like(t), self.sigma, None,
                                        f"candidate {self.name}")
        if self.kind == "velocity":
            Z = np.asarray(self.depths, float)
            return VelocityObservation(self.theta_deg, self.time, Z, np.zeros_like(Z),
                                       self.sigma, f"candidate {self.name}")
        return StoppingTimeObservation(self.theta_deg, 0.0, self.sigma)


def load_candidates(path):
    """The candidates of a TOML file; a one-line ValueError naming the file and line."""
    toml = Located(path)
    doc = toml.data
    toml.check_keys(doc, ("candidate",), "the candidates file")
    items = doc.get("candidate")
    if not isinstance(items, list) or not items or not all(isinstance(c, dict) for c in items):
        toml.fail("candidate", "the candidates file needs [[candidate]] tables")
    out, names = [], set()
    for c in items:
        name = c.get("name")
        if not isinstance(name, str) or not name or name in names:
            toml.fail("candidate", f"name = {show(name)}: each [[candidate]] needs a name of its "
                      "own (a non-empty string)")
        names.add(name)
        line = next((i for i, text in enumerate(toml.text.splitlines())
                     if f'"{name}"' in text or f"'{name}'" in text), 0)
        kind = c.get("kind")
        if kind not in KINDS:
            toml.fail("kind", f"candidate {name}: kind = {show(kind)} is not one of: "
                      f"{', '.join(KINDS)}", line)
        keys = {"interface": ("times",), "velocity": ("time", "depths"),
                "stopping_time": ()}[kind]
        toml.check_keys(c, ("name", "kind", "theta_deg", "sigma", *keys),
                        f"candidate {name} (kind {kind})", line)
        theta = toml.number(c, "theta_deg", f"candidate {name}", 0.0, 90.0, low_open=True,
                            high_open=True, after=line)
        sigma = toml.number(c, "sigma", f"candidate {name}", 0.0, 1e6, low_open=True,
                            after=line)
        fields = {}
        for key in keys:
            if key == "time":
                fields["time"] = toml.number(c, "time", f"candidate {name}", 0.0, 1e4,
                                             after=line)
                continue
            values = c.get(key)
            numbers = ([finite_number(v) for v in values] if isinstance(values, list) and values
                       else [None])
            if None in numbers or min(numbers) < 0.0:
                toml.fail(key, f"candidate {name}: {key} = {show(values)} must be a non-empty "
                          "list of finite numbers >= 0", line)
            fields[key] = tuple(sorted(numbers))
        out.append(Candidate(name, kind, theta, sigma, **fields))
    return out


def _jacobian(misfit_cls, campaign, candidate, best):
    """J_c (rows of the candidate's weighted residuals, columns the parameters) at ``best``.

    The candidate is predicted as the campaign will fit it: added to the campaign's data at its
    slope (so that the slope runs on the plan the refit will run: the same steps), a b(t)
    candidate with the campaign's ``interface_window`` (whose widths follow the model's own b
    where the source is friction alone; else the curve's speed and curvature, here those of
    the model's own b at ``best``, which one evaluation with b at the times gives; the model's own
    widths need no such evaluation). Taken on
    the candidate's own plan instead, the predicted sd of adding b(t) at 22 deg to Table 1
    (nz = 10, tests/test_design.py) was 0.28% from the refit's."""
    o = candidate.observation()
    field = candidate.kind  # the data set's field of its kind

    def misfit_of(o, **changes):
        d = campaign.dataset
        kept = {f: tuple(x for x in getattr(d, f) if x.theta_deg == candidate.theta_deg)
                for f in ("interface", "velocity", "stopping_time")}
        kept[field] = (*kept[field], o)
        dataset = dataclasses.replace(d, **kept)
        try:
            return misfit_cls(dataclasses.replace(campaign, dataset=dataset, **changes))
        except (ValueError, ArithmeticError) as err:
            raise ValueError(f"candidate {candidate.name}: cannot be planned: "
                             f"{' '.join(str(err).split())[:200]}") from None

    misfit = misfit_of(o)
    if candidate.kind == "interface" and any(
            isinstance(w, WindowedInterface) and w.travel == 0.0
            for g in misfit.groups for w in g["plan"].observe):
        # widths from the data: the candidate takes the model's own b (its data are zeros, so
        # r sigma is the model's b); widths chosen by the model need no such evaluation
        m = misfit_of(o, interface_window=0.0)
        r = np.asarray(m.residuals_physical(jnp.asarray(best)))[_rows(m, o)]
        o = dataclasses.replace(o, b=r * o.sigma)
        misfit = misfit_of(o)
    _, J = misfit.jacobian_physical(jnp.asarray(best))
    J = np.asarray(J)[_rows(misfit, o)]
    if not np.isfinite(J).all():
        raise ValueError(f"candidate {candidate.name}: its derivatives are not finite at the "
                         "best fit (a stopping time on a slope where the layer never stops?)")
    return J


def _rows(misfit, o):
    """The residuals of observation ``o`` in ``misfit`` (in the order of
    ``Misfit._residuals_of_solution``: per slope, b(t), then U(Z), then stopping times)."""
    at = 0
    for g in misfit.groups:
        for kind, size in (("interface", lambda x: len(x.t)), ("velocity", lambda x: len(x.Z)),
                           ("stops", lambda x: 1)):
            for x in g[kind]:
                if x is o:
                    return slice(at, at + size(x))
                at += size(x)
    raise LookupError("the observation is not in the misfit")


def _logdet(F):
    sign, value = np.linalg.slogdet(F)
    return value if sign > 0 else -np.inf


def _sd(F, names):
    try:
        cov = np.linalg.inv(F)
    except np.linalg.LinAlgError:
        return dict.fromkeys(names)
    d = np.diag(cov)
    return {n: (float(np.sqrt(v)) if v > 0 else None) for n, v in zip(names, d, strict=True)}


def rank(F, rows, names):
    """[{candidate, gain, predicted_sd}] for each candidate's J_c in ``rows``, best first."""
    base = _logdet(F)
    out = []
    for name, J in rows.items():
        G = F + J.T @ J
        out.append({"candidate": name, "gain": float(_logdet(G) - base),
                    "predicted_sd": _sd(G, names)})
    return sorted(out, key=lambda r: -r["gain"])


@x64
def design(campaign, candidates, *, pick=1, fit=None, log=None):
    """Rank ``candidates`` for ``campaign`` at its best fit (module docstring); returns the
    JSON-ready record. fit: a fit record to use (default: the campaign is fitted first)."""
    from jaxflow.calibrate.fit import calibrate
    from jaxflow.calibrate.model import Misfit

    if not 1 <= pick <= len(candidates):
        raise ValueError(f"--pick = {pick} must be an integer in [1, {len(candidates)}] (the "
                         "number of candidates)")
    start = time.perf_counter()
    if fit is None:
        fit = calibrate(campaign, log=log)
    misfit = Misfit(campaign)
    names = list(misfit.names)
    best = np.array([fit["parameters"][n] for n in names], float)
    _, J = misfit.jacobian_physical(jnp.asarray(best))
    F = np.asarray(J).T @ np.asarray(J)
    rows = {c.name: _jacobian(Misfit, campaign, c, best) for c in candidates}
    ranking = rank(F, rows, names)
    chosen, G, remaining = [], F.copy(), dict(rows)
    for _ in range(pick):
        top = rank(G, remaining, names)[0]
        chosen.append(top)
        G = G + rows[top["candidate"]].T @ rows[top["candidate"]]
        del remaining[top["candidate"]]
    return {
        "campaign": str(campaign.path), "dataset": campaign.dataset.name, "names": names,
        "best": {"parameters": dict(zip(names, best.tolist(), strict=True)),
                 "misfit": fit["misfit"]},
        "current_sd": _sd(F, names), "ranking": ranking, "greedy": chosen,
        "candidates": [dataclasses.asdict(c) for c in candidates],
        "definition": "gain = log det(F + J_c^T J_c) - log det F at the best fit (F = J^T J of "
                      "the campaign's weighted residuals); predicted_sd from (F + J_c^T J_c)^-1",
        "wall_time_s": time.perf_counter() - start,
        "provenance": provenance([campaign.path, *getattr(campaign.dataset, "files", ())]),
    }
