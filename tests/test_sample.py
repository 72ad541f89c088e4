"""Posterior sampling (jaxflow sample): the sampler against a posterior integrated on a grid, the
log density against an independent formula, priors parsed and refused, the record's keys, and
the command without BlackJAX.

The known posterior: one stopping time of the paper's Table 1 (1.3 s at 22 deg) with a wide sigma
(0.4 s), at nz = 10, delta fixed at 25 deg and nu free with its default prior (log-uniform on
[1e-6, 2e-4] m^2/s). The datum barely bounds nu, so the posterior is far from Gaussian and much
of its shape comes from the prior and the Jacobian of the transform: the grid's mean moves by 24
Monte Carlo standard errors (of 300 effective draws) without the prior's 1/nu, and by 9 without
the Jacobian (both checked when the test was written). The grid integrates exp(-chi2/2)/nu in
nu itself, with no transform, no Jacobian and no sampler.
"""

import json
import math
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SMALL_CAMPAIGN as CAMPAIGN

from jaxflow.calibrate import Misfit, load_campaign
from jaxflow.cli import main

ROOT = pathlib.Path(__file__).resolve().parents[1]
try:
    import blackjax  # noqa: F401
    HAVE_BLACKJAX = True
except ImportError:
    HAVE_BLACKJAX = False
needs_blackjax = pytest.mark.skipif(not HAVE_BLACKJAX,
                                    reason='blackjax is not installed: pip install ".[test]"')

ONE_STOP = """[dataset]
name = "one stopping time"
source = "Table 1 of the paper at 22 deg, sigma widened to 0.4 s for the test"
synthetic = false
[scene]
h = 0.02
b0 = 0.005
[[stopping_time]]
theta_deg = 22.0
value = 1.3
sigma = 0.4
"""
NU = "nu = { initial = 1e-5, bounds = [1e-6, 2e-4] }"
KEYS = {"parameters", "divergences", "draws", "wall_time_s", "chains", "warmup", "seed",
        "acceptance_rate", "provenance"}
SUMMARY = {"mean", "sd", "q05", "q50", "q95", "rhat", "ess_bulk"}


def write(folder, parameters=NU, fixed="delta_deg = 25.0", name="c.toml", one_stop=False):
    """A campaign on the Table 1 stopping times (or on ONE_STOP) in ``folder``."""
    dataset = ROOT / "data" / "lusso2017"
    if one_stop:
        dataset = folder / "one_stop"
        dataset.mkdir(exist_ok=True)
        (dataset / "manifest.toml").write_text(ONE_STOP)
    path = folder / name
    path.write_text(CAMPAIGN.format(dataset=dataset, parameters=parameters, fixed=fixed))
    return path


def grid_moments(misfit, low, high, points=4001):
    """(mean, sd, kurtosis) of nu under exp(-chi2/2)/nu on [low, high], by the trapezoidal rule
    on a grid even in log nu (the density in nu times the grid's d nu)."""
    nu = np.geomspace(low, high, points)
    chi2 = np.asarray(jax.jit(jax.vmap(lambda v: misfit.value_physical(v[None])))(
        jnp.asarray(nu)))
    w = np.exp(-0.5 * (chi2 - chi2.min())) / nu
    mass = np.trapezoid(w, nu)
    mean = np.trapezoid(w * nu, nu) / mass
    var = np.trapezoid(w * (nu - mean) ** 2, nu) / mass
    m4 = np.trapezoid(w * (nu - mean) ** 4, nu) / mass
    return mean, math.sqrt(var), m4 / var**2


@needs_blackjax
@pytest.mark.parametrize("chain_method", ["vectorized", "sequential"])
def test_sampler_matches_the_posterior_on_a_grid(tmp_path, chain_method):
    """jaxflow sample end to end (command line, record, plot) against the grid, with the chains
    under vmap and one after another (the same keys, but not the same draws: NUTS amplifies the
    batched misfit's round-off, so each method is checked against the grid on its own).

    Tolerances: 4 Monte Carlo standard errors, mean: sd / sqrt(ESS); sd: sd sqrt((kurtosis - 1)
    / (4 ESS)), the standard error of a sample sd with that kurtosis (ESS draws). Four standard
    errors fail a correct sampler with probability 6e-5 each; a Jacobian or prior dropped moves
    the mean by 9 to 24 of them (module docstring)."""
    campaign = write(tmp_path, one_stop=True)
    out, plot = tmp_path / "s.json", tmp_path / "s.png"
    assert main(["sample", str(campaign), "--json", str(out), "--plot", str(plot), "--chains",
                 "2", "--warmup", "200", "--draws", "500", "--seed", "3", "--chain-method",
                 chain_method, "--quiet"]) == 0
    record = json.loads(out.read_text())
    assert record["chain_method"] == chain_method
    assert KEYS <= set(record) and plot.stat().st_size > 0
    assert set(record["parameters"]) == {"nu"} and set(record["parameters"]["nu"]) == SUMMARY
    assert len(record["draws"]["nu"]) == 2 * 500
    assert (record["chains"], record["warmup"], record["seed"]) == (2, 200, 3)
    nu = record["parameters"]["nu"]
    mean, sd, kurtosis = grid_moments(Misfit(load_campaign(campaign)), 1e-6, 2e-4)
    ess = nu["ess_bulk"]
    assert ess > 100  # a few hundred from 1000 NUTS draws; below 100 the errors above are loose
    assert abs(nu["mean"] - mean) < 4 * sd / math.sqrt(ess), (nu, mean, sd)
    assert abs(nu["sd"] - sd) < 4 * sd * math.sqrt((kurtosis - 1) / (4 * ess)), (nu, sd)
    # R-hat of chains that mix: 1.05 is a loose version of the usual 1.01 for 500 draws a chain
    assert nu["rhat"] < 1.05 and record["divergences"] == 0
    draws = np.asarray(record["draws"]["nu"])
    assert draws.min() >= 1e-6 and draws.max() <= 2e-4  # inside the bounds, by construction


def test_log_density_is_chi2_jacobian_and_prior(tmp_path):
    """The target against an independent formula: -chi2/2 + log dp/dx (written out for the
    sigmoid map: nu = exp(lo + (hi - lo) s), delta = lo + (hi - lo) s, s = sigmoid(x)) + log
    prior (uniform in log nu: 1/nu; a normal on delta). Differences between two points, so the
    dropped constants cancel; to 1e-9 relative to the terms' size (float64 round-off of a chi2
    of order 10^2 and of the logs, with ten orders to spare)."""
    from jaxflow.calibrate.sample import log_density

    campaign = write(tmp_path, parameters=NU + "\ndelta_deg = { initial = 25.5, bounds = "
                     "[24.5, 30.0], prior = { normal = [25.5, 0.4] } }", fixed="")
    misfit = Misfit(load_campaign(campaign))
    target = jax.jit(log_density(misfit))

    def independent(x):
        s = 1.0 / (1.0 + np.exp(-np.asarray(x)))
        lo, hi = np.log(1e-6), np.log(2e-4)
        nu = math.exp(lo + (hi - lo) * s[0])
        delta = 24.5 + 5.5 * s[1]
        chi2 = float(misfit.value_physical(jnp.asarray([nu, delta])))
        log_jacobian = (math.log(nu * (hi - lo) * s[0] * (1 - s[0]))
                        + math.log(5.5 * s[1] * (1 - s[1])))
        return -0.5 * chi2 + log_jacobian - math.log(nu) - 0.5 * ((delta - 25.5) / 0.4) ** 2

    a, b = np.array([-0.3, -1.2]), np.array([0.8, -0.4])
    expected = independent(a) - independent(b)
    got = float(target(jnp.asarray(a)) - target(jnp.asarray(b)))
    assert abs(got - expected) < 1e-9 * max(1.0, abs(independent(a))), (got, expected)


@pytest.mark.parametrize("prior, message", [
    ('"gaussian"', 'must be "uniform" or { normal = [mean, sd] }'),
    ("{ normal = [26.0] }", 'must be "uniform" or { normal = [mean, sd] }'),
    ("{ normal = [26.0, 0.5], extra = 1 }", 'must be "uniform" or { normal = [mean, sd] }'),
    ('{ normal = [26.0, "a"] }', 'must be "uniform" or { normal = [mean, sd] }'),
    ("{ normal = [26.0, 0.0] }", "prior normal sd = 0 deg must be > 0"),
    ("{ normal = [31.0, 0.5] }", "prior normal mean = 31 deg must lie within its bounds"),
])
def test_bad_priors_are_refused_in_one_line(tmp_path, prior, message):
    campaign = write(tmp_path, parameters=NU + "\ndelta_deg = { initial = 25.5, bounds = "
                     f"[24.5, 30.0], prior = {prior} }}", fixed="")
    with pytest.raises(ValueError) as err:
        load_campaign(campaign)
    text = str(err.value)
    assert message in text and "\n" not in text and f"{campaign}:" in text


def test_priors_are_read(tmp_path):
    """The default prior, uniform in the fitted variable, and a normal one, as parsed."""
    campaign = load_campaign(write(tmp_path, parameters=NU + "\ndelta_deg = { initial = 25.5, "
                                   "bounds = [24.5, 30.0], prior = { normal = [25.5, 0.4] } }",
                                   fixed=""))
    assert [p.prior for p in campaign.free] == [("uniform",), ("normal", 25.5, 0.4)]


def test_sample_without_blackjax_says_how_to_install_it(tmp_path):
    """The package and the command line import without BlackJAX; jaxflow sample then exits 2
    with one line naming the extra, before reading the campaign."""
    code = ("import sys; sys.modules['blackjax'] = None\n"
            "import jaxflow, jaxflow.calibrate, jaxflow.calibrate.sample\n"
            "from jaxflow.cli import main\n"
            f"sys.exit(main(['sample', {str(tmp_path / 'absent.toml')!r}]))\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin",
                                        "JAXFLOW_CACHE_DIR": "off"})
    assert run.returncode == 2, run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and 'pip install ".[bayes]"' in lines[0]


@needs_blackjax
@pytest.mark.parametrize("option, value", [("--chains", "0"), ("--draws", "2"),
                                           ("--warmup", "-1"), ("--seed", "-4")])
def test_bad_sampler_options_exit_2(tmp_path, capsys, option, value):
    campaign = write(tmp_path)
    assert main(["sample", str(campaign), "--json", str(tmp_path / "s.json"), option,
                 value]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and option in err[0] and "must be an integer" in err[0]
    assert not (tmp_path / "s.json").exists()


def test_auto_runs_chains_in_turn_on_one_cpu_device_and_at_once_on_several():
    from jaxflow.calibrate.sample import resolved_chain_method
    assert [resolved_chain_method(m) for m in ("vectorized", "sequential")] == [
        "vectorized", "sequential"]
    code = ("import jax; from jaxflow.calibrate.sample import resolved_chain_method; "
            "print(len(jax.devices()), resolved_chain_method('auto'))")
    for flags, expected in (("", "1 sequential"),
                            ("--xla_force_host_platform_device_count=2", "2 vectorized")):
        run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             cwd=ROOT, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin",
                                            "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"})
        assert run.stdout.split() == expected.split(), run.stderr


@needs_blackjax
def test_bad_chain_method_is_refused_in_one_line(tmp_path, capsys):
    campaign = write(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        main(["sample", str(campaign), "--json", str(tmp_path / "s.json"), "--chain-method",
              "parallel"])
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_.value.code == 2 and len(err) == 1 and "--chain-method" in err[0]
    assert "'parallel'" in err[0] and "vectorized" in err[0] and "sequential" in err[0]
    from jaxflow.calibrate.sample import sample
    with pytest.raises(ValueError, match=r"--chain-method = 'parallel' must be one of "
                                         r"auto, vectorized, sequential"):
        sample(load_campaign(campaign), chain_method="parallel")
    assert not (tmp_path / "s.json").exists()


@needs_blackjax
@pytest.mark.parametrize("contents, fragment", [
    (None, "--from: "), ("{", "not a fit record"),
    ('{"parameters": {"delta_deg": 25.0}, "initial": {"parameters": {"delta_deg": 25.0}}, '
     '"misfit": 1}', "not a fit record of this campaign"),
])
def test_sample_from_a_bad_fit_record_exits_2(tmp_path, capsys, contents, fragment):
    """--from is read before any work: a missing, broken or other campaign's record is one line
    and exit 2, nothing written."""
    campaign = write(tmp_path)
    record = tmp_path / "fit.json"
    if contents is not None:
        record.write_text(contents)
    assert main(["sample", str(campaign), "--json", str(tmp_path / "s.json"), "--from",
                 str(record)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and fragment in err[0] and "--from" in err[0]
    assert not (tmp_path / "s.json").exists()
