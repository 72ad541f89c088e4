"""Posterior sampling of a campaign's free parameters with NUTS (BlackJAX, an optional extra).

The target, in the fitted (unconstrained) variables x of :class:`~jaxflow.calibrate.model.Misfit`:

    log pi(x) = -chi2(p(x)) / 2 + log |det dp/dx| + sum_k log prior_k(p_k),

chi2 the campaign's misfit (Gaussian errors with the stated sigmas), p(x) the map to physical
units (a sigmoid into the box, log for nu, mu2's limit following delta), its log-Jacobian
computed by forward mode (a triangular map of two or three variables), and each parameter's
prior: ``uniform`` in its fitted variable (log-uniform for nu, the default) or ``{ normal =
[mean, sd] }`` in physical units, both truncated to the bounds. The misfit's gradient is forward
mode behind a custom VJP (:meth:`Misfit.objective`), which NUTS's reverse-mode calls take.

Chains start at the best fit (a fit is run first unless one is given), each moved by a draw of
the Gauss-Newton covariance in x; that covariance is also the initial inverse mass matrix (dense)
of BlackJAX's window adaptation (Stan's: step size by dual averaging, mass matrix from the
windows' draws), run either on every chain at once under ``jax.vmap``, the chains sharded over
the devices as :func:`~jaxflow.simulate.simulate_batch` shards a batch, or on one chain after
another, which keeps the solver's skipped steps skipped (the default on a single CPU device; a
host callback counts the steps for the progress lines). Draws follow in chunks (a progress line
after each).

Diagnostics: R-hat and bulk ESS of Vehtari et al. (2021), BlackJAX's
``potential_scale_reduction`` and ``effective_sample_size`` applied to the rank-normalised draws
of the split chains (each chain cut in two halves).
"""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxflow._numerics import x64
from jaxflow._provenance import provenance
from jaxflow.calibrate.campaign import UNITS

INSTALL = 'jaxflow sample needs BlackJAX, which is not installed: pip install ".[bayes]"'
# a chain starts this many Gauss-Newton standard deviations (in x) around the best fit, at most
# JITTER_LIMIT in x: dispersed enough for R-hat to compare chains that began apart, near enough
# that warm-up need not first descend from far out
JITTER = 1.0
JITTER_LIMIT = 1.0
CHUNKS = 20  # progress lines during the draws
TARGET_ACCEPTANCE = 0.8  # BlackJAX's (and Stan's) default


def require_blackjax():
    """Raise the one-line ValueError saying how to install BlackJAX when it is absent."""
    try:
        import blackjax  # noqa: F401
    except ImportError:
        raise ValueError(INSTALL) from None


def log_prior(misfit):
    """p -> sum_k log prior_k(p_k) (constants dropped) for ``misfit``'s free parameters."""
    priors = [p.prior for p in misfit.campaign.free]
    log_scale = [bool(v) for v in misfit.log]

    def f(p):
        total = jnp.zeros((), p.dtype)
        for k, prior in enumerate(priors):
            if prior[0] == "normal":
                total = total - 0.5 * ((p[k] - prior[1]) / prior[2]) ** 2
            elif log_scale[k]:  # uniform in log p: density 1/p in p
                total = total - jnp.log(p[k])
        return total
    return f


def log_density(misfit):
    """x -> log pi(x), the module docstring's target, for a Misfit (or anything with its
    ``objective``, ``to_physical``, ``log`` and ``campaign.free``)."""
    prior = log_prior(misfit)

    def f(x):
        p = misfit.to_physical(x)
        jac = jax.jacfwd(misfit.to_physical)(x)
        _, logdet = jnp.linalg.slogdet(jac)
        return -0.5 * misfit.objective(x) + logdet + prior(p)
    return f


def gauss_newton_x(misfit, best):
    """The Gauss-Newton covariance in the fitted variables at physical ``best`` (None when
    J^T J is singular): (J_p dp/dx)^T (J_p dp/dx), inverted."""
    x = jnp.asarray(misfit.to_unconstrained(best))
    _, J = jax.jit(misfit.jacobian_physical)(jnp.asarray(best))
    Jx = np.asarray(J) @ np.asarray(jax.jacfwd(misfit.to_physical)(x))
    F = Jx.T @ Jx
    w = np.linalg.eigvalsh(F)
    if w.min() <= 1e-12 * max(w.max(), 1e-300):
        return None
    return np.linalg.inv(F)


def start_points(x_best, cov, chains, key):
    """``chains`` starting points around x_best: draws of N(x_best, JITTER^2 cov), clipped to
    JITTER_LIMIT from it in each variable (identity covariance when cov is None)."""
    n = x_best.shape[0]
    try:
        L = np.linalg.cholesky(cov) if cov is not None else np.eye(n) * 0.1
    except np.linalg.LinAlgError:  # J^T J invertible but its inverse not numerically positive
        L = np.eye(n) * 0.1
    z = np.asarray(jax.random.normal(key, (chains, n)))
    step = np.clip(JITTER * z @ L.T, -JITTER_LIMIT, JITTER_LIMIT)
    return jnp.asarray(x_best[None, :] + step)


def split_rank_normalised(draws):
    """(chains, samples) -> (2 chains, samples // 2) of normal scores of the pooled ranks."""
    draws = np.asarray(draws, float)
    half = draws.shape[1] // 2
    split = np.concatenate([draws[:, :half], draws[:, half:2 * half]], axis=0)
    ranks = np.argsort(np.argsort(split, axis=None, kind="stable"), kind="stable")
    ranks = ranks.reshape(split.shape) + 1.0
    return np.asarray(jax.scipy.special.ndtri((ranks - 0.375) / (split.size + 0.25)))


def diagnostics(draws):
    """(R-hat, bulk ESS) of one parameter's draws (chains, samples): BlackJAX's estimators on
    the split, rank-normalised chains (module docstring)."""
    import blackjax

    z = jnp.asarray(split_rank_normalised(draws))
    return (float(blackjax.diagnostics.potential_scale_reduction(z)),
            float(blackjax.diagnostics.effective_sample_size(z)))


def _shard(tree):
    """The chains' leading axis sharded over the devices when they divide it (else as it is)."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = jax.devices()
    chains = jax.tree_util.tree_leaves(tree)[0].shape[0]
    if chains % len(devices):
        return tree
    mesh = Mesh(np.array(devices), ("chains",))
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec("chains")))


CHAIN_METHODS = ("auto", "vectorized", "sequential")


def resolved_chain_method(chain_method):
    """"auto": one chain after another on a single CPU device, where a batch of chains runs no
    faster than its chains in turn and pays for the steps they would skip (docs/sampler_cost.md);
    vectorized where the chains can run in parallel (several devices, or an accelerator)."""
    if chain_method not in CHAIN_METHODS:
        raise ValueError(f"--chain-method = {chain_method!r} must be one of "
                         f"{', '.join(CHAIN_METHODS)}")
    if chain_method != "auto":
        return chain_method
    devices = jax.devices()
    return "sequential" if len(devices) == 1 and devices[0].platform == "cpu" else "vectorized"


def run_chains(logdensity, x0, key, *, warmup, draws, inverse_mass=None, progress=None,
               chain_method="auto"):
    """NUTS on every row of x0 (chains, n): window adaptation for ``warmup`` steps, then
    ``draws`` draws. Returns (positions (chains, draws, n), info dict, timings).

    chain_method: "vectorized" runs the chains at once under ``jax.vmap`` (sharded over the
    devices); "sequential" runs them one after another with the same compiled program and the
    same random keys (each chain is the same Markov chain up to the batched misfit's round-off,
    which NUTS amplifies: the draws differ, the posterior does not); "auto" (the default): see
    :func:`resolved_chain_method`. Under ``vmap``
    every conditional of the solver becomes a select, so a vectorized chain pays for the steps
    it would skip (after the stop, past the last observation) and for the longest trajectory of
    the batch; sequential chains do not (docs/sampler_cost.md measures the trade)."""
    import blackjax

    chain_method = resolved_chain_method(chain_method)
    progress = progress or (lambda msg: None)
    chains, n = x0.shape
    imm = jnp.asarray(inverse_mass if inverse_mass is not None else np.eye(n))
    every, seen = max(1, math.ceil(warmup / CHUNKS)), []
    sequential = chain_method == "sequential"
    label, after = [""], [0]  # "of chain c/C" while one chain runs at a time; chains after it

    def tick():  # on the host, once per warm-up step (of all the chains together, or of one)
        seen.append(time.perf_counter())
        done = len(seen)
        if done % every == 0 or done == warmup:
            elapsed = seen[-1] - seen[0]
            who = label[0] or f"of {chains} chains"
            left = elapsed / max(done - 1, 1) * (warmup - done + after[0] * warmup)
            progress(f"jaxflow sample: warm-up step {done}/{warmup} {who}; elapsed "
                     f"{elapsed:.0f} s, about {left:.0f} s of warm-up left")

    def count(state, info, adaptation_state):
        # a callback without batched arguments fires once per step under vmap, not per chain
        jax.debug.callback(tick)

    adaptation = blackjax.window_adaptation(
        blackjax.nuts, logdensity, is_mass_matrix_diagonal=False,
        initial_inverse_mass_matrix=imm, target_acceptance_rate=TARGET_ACCEPTANCE,
        adaptation_info_fn=count)
    warm_key, draw_key = jax.random.split(key)
    warm_keys = jax.random.split(warm_key, chains)

    def adapt(k, x):
        (state, parameters), _ = adaptation.run(k, x, num_steps=warmup)
        return state, parameters

    start = time.perf_counter()
    if sequential:
        adapt_one, results = jax.jit(adapt), []
        for c in range(chains):
            label[0], after[0], seen[:] = f"of chain {c + 1}/{chains}", chains - 1 - c, []
            results.append(jax.block_until_ready(adapt_one(warm_keys[c], jnp.asarray(x0[c]))))
        label[0] = ""
        states, parameters = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *results)
    else:
        states, parameters = jax.block_until_ready(jax.jit(jax.vmap(adapt))(
            *_shard((warm_keys, x0))))
    warm_time = time.perf_counter() - start
    progress(f"jaxflow sample: warm-up of {warmup} steps on {chains} chains done in "
             f"{warm_time:.0f} s (with compilation)")

    chunk = max(1, math.ceil(draws / CHUNKS))

    def nuts_step(state, p, kk):
        return blackjax.nuts(logdensity, **p).step(kk, state)

    def record(state, info):
        return (state.position, info.is_divergent, info.acceptance_rate,
                info.num_integration_steps)

    @jax.jit
    def run(states, parameters, key):
        def one(carry, k):
            state, info = jax.vmap(nuts_step)(carry, parameters, jax.random.split(k, chains))
            return state, record(state, info)
        return jax.lax.scan(one, states, jax.random.split(key, chunk))

    @jax.jit
    def run_one(state, parameters, key, c):  # chain c alone, with the keys of the vmapped run
        def one(carry, k):
            state, info = nuts_step(carry, parameters, jax.random.split(k, chains)[c])
            return state, record(state, info)
        return jax.lax.scan(one, state, jax.random.split(key, chunk))

    def chain(tree, c):
        return jax.tree_util.tree_map(lambda a: a[c], tree)

    def run_sequential(states, parameters, key):
        got = [run_one(chain(states, c), chain(parameters, c), key, c) for c in range(chains)]
        # (state, outputs) of each chain, stacked along the chain axis as vmap does
        return (jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[g[0] for g in got]),
                jax.tree_util.tree_map(lambda *a: jnp.stack(a, axis=1), *[g[1] for g in got]))

    out, begun = [], time.perf_counter()
    for i, k in enumerate(jax.random.split(draw_key, math.ceil(draws / chunk))):
        states, got = jax.block_until_ready(
            (run_sequential if sequential else run)(states, parameters, k))
        out.append([np.asarray(a) for a in got])
        done = min((i + 1) * chunk, draws)
        elapsed = time.perf_counter() - begun
        progress(f"jaxflow sample: draw {done}/{draws} of {chains} chains; elapsed "
                 f"{elapsed:.0f} s, about {elapsed / done * (draws - done):.0f} s left")
    positions, divergent, acceptance, steps = (np.concatenate(a, axis=0)[:draws]
                                               for a in zip(*out, strict=True))
    info = {"divergent": divergent, "acceptance": acceptance, "integration_steps": steps,
            "step_size": np.asarray(parameters["step_size"]).tolist()}
    timings = {"warmup_wall_time_s": warm_time,
               "sampling_wall_time_s": time.perf_counter() - begun}
    return np.swapaxes(positions, 0, 1), info, timings


def summary(values):
    """{mean, sd, q05, q50, q95, rhat, ess_bulk} of one parameter's draws (chains, samples)."""
    flat = np.ravel(values)
    rhat, ess = diagnostics(values)
    q05, q50, q95 = np.quantile(flat, [0.05, 0.5, 0.95])
    return {"mean": float(flat.mean()), "sd": float(flat.std(ddof=1)), "q05": float(q05),
            "q50": float(q50), "q95": float(q95), "rhat": rhat, "ess_bulk": ess}


@x64
def sample(campaign, *, chains=4, draws=1000, warmup=1000, seed=0, fit=None, log=None,
           progress=None, chain_method="auto"):
    """Sample the posterior of ``campaign``'s free parameters (module docstring); returns the
    JSON-ready record (calibration/README.md). fit: a fit record of this campaign to start from
    (default: :func:`~jaxflow.calibrate.fit.calibrate` is run first); chain_method: "auto",
    "vectorized" or "sequential" (:func:`run_chains`; the record holds the one that ran)."""
    require_blackjax()
    from jaxflow.calibrate.fit import X_LIMIT, calibrate
    from jaxflow.calibrate.model import Misfit

    for option, value, low in (("--chains", chains, 1), ("--draws", draws, 4),
                               ("--warmup", warmup, 10)):
        if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= 10**6:
            raise ValueError(f"{option} = {value!r} must be an integer in [{low}, 1000000]")
    if not (isinstance(seed, int) and 0 <= seed < 2**63):
        raise ValueError(f"--seed = {seed!r} must be an integer in [0, 2^63)")
    chain_method = resolved_chain_method(chain_method)
    log = log or (lambda msg: None)
    progress = progress or (lambda msg: None)
    start = time.perf_counter()
    if fit is None:
        fit = calibrate(campaign, log=progress)
    misfit = Misfit(campaign)
    names = misfit.names
    best = np.array([fit["parameters"][n] for n in names], float)
    with np.errstate(divide="ignore"):
        x_best = np.clip(np.asarray(misfit.to_unconstrained(best)), -X_LIMIT, X_LIMIT)
    cov = gauss_newton_x(misfit, np.asarray(misfit.to_physical(jnp.asarray(x_best))))
    key_start, key_run = jax.random.split(jax.random.key(seed))
    x0 = start_points(x_best, cov, chains, key_start)
    logdensity = log_density(misfit)
    progress(f"jaxflow sample: {chains} chains of {warmup} warm-up steps and {draws} draws from "
             f"the best fit; compiling ...")
    positions, info, timings = run_chains(logdensity, x0, key_run, warmup=warmup, draws=draws,
                                          inverse_mass=cov, progress=progress,
                                          chain_method=chain_method)
    physical = np.asarray(jax.vmap(jax.vmap(misfit.to_physical))(jnp.asarray(positions)))
    if not np.isfinite(physical).all():
        raise ValueError(f"{campaign.path}: the chains reached parameters that are not finite; "
                         "no record written")
    parameters = {n: summary(physical[:, :, k]) for k, n in enumerate(names)}
    divergences = int(np.sum(info["divergent"]))
    wall = time.perf_counter() - start
    ess_min = min(p["ess_bulk"] for p in parameters.values())
    record = {
        "campaign": str(campaign.path), "dataset": campaign.dataset.name,
        "synthetic_data": campaign.dataset.synthetic, "rheology": campaign.rheology,
        "scheme": campaign.scheme, "nz": campaign.nz, "units": {n: UNITS[n] for n in names},
        "priors": {p.name: (p.prior[0] if p.prior[0] == "uniform" else
                            {"normal": [p.prior[1], p.prior[2]]}) for p in campaign.free},
        "parameters": parameters, "divergences": divergences,
        "chains": chains, "chain_method": chain_method, "warmup": warmup,
        "draws_per_chain": draws, "seed": seed,
        "acceptance_rate": float(np.mean(info["acceptance"])),
        "step_size": info["step_size"],
        "mean_integration_steps": float(np.mean(info["integration_steps"])),
        "best": {"parameters": dict(zip(names, best.tolist(), strict=True)),
                 "misfit": fit["misfit"]},
        "gauss_newton_sd": fit.get("uncertainty"),
        "wall_time_s": wall, **timings,
        "ess_bulk_per_s": ess_min / wall,
        "draws": {n: physical[:, :, k].ravel().tolist() for k, n in enumerate(names)},
        "draws_layout": "chain after chain, draws_per_chain each",
        "provenance": provenance([campaign.path, *getattr(campaign.dataset, "files", ())]),
    }
    if divergences:
        log(f"jaxflow sample: {divergences} divergent transitions: the draws near them may be "
            "biased (a funnel or a wall the step size cannot follow)")
    return record


def plot_corner(record, path):
    """A corner plot: each parameter's histogram on the diagonal, 2-D histograms of the pairs
    below it, the best fit marked (nu on log axes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    names = list(record["parameters"])
    n = len(names)
    draws = {k: np.asarray(v) for k, v in record["draws"].items()}
    # log axes for nu where its draws span a decade or more (Table 1), linear where they do not
    # (a log axis over 2% shows no tick labels)
    log_scale = {k: record["units"][k] == "m^2/s" and draws[k].max() > 10.0 * draws[k].min()
                 for k in names}
    fig, axes = plt.subplots(n, n, figsize=(2.6 * n + 0.8, 2.6 * n + 0.6), squeeze=False,
                             constrained_layout=True)

    def bins(k):
        v = draws[k]
        return (np.geomspace(v.min(), v.max(), 41) if log_scale[k]
                else np.linspace(v.min(), v.max(), 41))
    for i, a in enumerate(names):
        for j, b in enumerate(names):
            ax = axes[i][j]
            if j > i:
                ax.axis("off")
                continue
            if i == j:
                ax.hist(draws[a], bins=bins(a), color="C0", histtype="stepfilled", alpha=0.6)
                p = record["parameters"][a]
                for q in ("q05", "q95"):
                    ax.axvline(p[q], color="0.3", ls=":", lw=1)
                ax.set_yticks([])
            else:
                ax.hist2d(draws[b], draws[a], bins=[bins(b), bins(a)], cmap="Blues")
                ax.plot(record["best"]["parameters"][b], record["best"]["parameters"][a], "x",
                        color="C3", ms=8, mew=2)
                if log_scale[a]:
                    ax.set_yscale("log")
            ax.axvline(record["best"]["parameters"][b], color="C3", lw=1)
            if log_scale[b]:
                ax.set_xscale("log")
                ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            if i != j and log_scale[a]:
                ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            if not log_scale[b]:
                ax.ticklabel_format(axis="x", useOffset=False)
            if i != j and not log_scale[a]:
                ax.ticklabel_format(axis="y", useOffset=False)
            if i == n - 1:
                ax.set_xlabel(f"{b} [{record['units'][b]}]")
            if j == 0 and i > 0:
                ax.set_ylabel(f"{a} [{record['units'][a]}]")
    fig.suptitle(f"{record['dataset']}: posterior, {record['chains']} chains x "
                 f"{record['draws_per_chain']} draws, {record['divergences']} divergences\n"
                 "(red: best fit; dotted: 90% interval)", fontsize=9)
    fig.savefig(path, dpi=100, format="png")
    plt.close(fig)
