"""Several starts of a fit: space-filling initial points, and the distinct minima they reach.

Start 1 is the campaign's initial point; starts 2..N are a seeded Latin hypercube in the fitted
variables (the fractions u = sigmoid(x) of each parameter's range, log for nu, the gap above delta
for a mu2 whose limit follows delta): each parameter's range is cut into N - 1 equal slices, each
slice holds one start, and the slices of different parameters are paired at random
(``numpy.random.default_rng(seed)``, reproducible across platforms).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

# Two ends of starts are the same minimum when every parameter differs by less than this fraction
# of its range (fitted variables). A minimum that L-BFGS reaches to the default tolerance is
# pinned far more tightly (the twin's delta to 1e-6 of its 5 deg range), and minima worth telling
# apart lie farther apart than 0.1% of a range.
SEPARATION = 1e-3


def latin_hypercube(misfit, n, seed, limit):
    """n start points x (fitted variables, |x| <= limit) for ``misfit``'s free parameters."""
    if n <= 0:
        return []
    rng = np.random.default_rng(seed)
    k = len(misfit.names)
    slices = np.stack([rng.permutation(n) for _ in range(k)], axis=1)
    u = (slices + rng.uniform(size=(n, k))) / n
    x = np.clip(np.log(u / (1.0 - u)), -limit, limit)
    return [jnp.asarray(row) for row in x]


def distinct_minima(misfit, ends):
    """The distinct points that the starts reached, lowest misfit first.

    ends: per start {start, parameters, misfit, converged}. Each minimum: its lowest end's
    parameters, misfit and convergence, ``count`` (how many starts reached it), ``starts`` (their
    numbers, 1 = the campaign's initial point) and ``best`` (true for the first)."""
    minima = []
    for end in sorted(ends, key=lambda e: e["misfit"]):
        u = misfit.fractions([end["parameters"][n] for n in misfit.names])
        for m in minima:
            if np.max(np.abs(u - m["u"])) < SEPARATION:
                m["count"] += 1
                m["starts"].append(end["start"])
                break
        else:
            minima.append({"parameters": end["parameters"], "misfit": end["misfit"],
                           "converged": end["converged"], "count": 1, "starts": [end["start"]],
                           "best": not minima, "u": u})
    for m in minima:
        del m["u"]
    return minima
