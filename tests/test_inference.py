"""Inference you can trust (issue 13): fits that report what they found (the best point, warnings),
mu2 > delta by construction, several starts, profile likelihoods.

The fits run on a tiny twin made here (two slopes, six b(t) samples each, nz = 10, from the
projection scheme at nu = 5e-5 m^2/s, delta = 26 deg, every sample moved by +-1 sigma in turn so
that chi2 is about the number of samples), the profiles on the paper's Table 1 stopping times at
nz = 10: the cheap campaigns whose compiled programs the tests share.
"""

import json
import math
import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxflow.calibrate import Misfit, calibrate, load_campaign
from jaxflow.calibrate.campaign import MU2_GAP_DEG
from jaxflow.calibrate.diagnose import REDUCED_CHI2_LIMIT
from jaxflow.calibrate.fit import bounded_step
from jaxflow.calibrate.starts import latin_hypercube
from jaxflow.cli import main
from jaxflow.rheology import ConstantViscosity
from jaxflow.scene import Scene
from jaxflow.simulate import simulate

ROOT = pathlib.Path(__file__).resolve().parents[1]
NZ = 10
SIGMA = 1e-4  # m
TRUTH = {"nu": 5e-5, "delta_deg": 26.0}

# interface_window = 0: the tiny twin's data are the model's own b at the data times at nz = 10
# (write_twin), so a fit at nz = 10 recovers the truth exactly; with the default windows (1.5
# cells, which average b otherwise than b of the records at this 2 mm grid) the well-posed fit
# ended at reduced chi2 67.8
TWIN = """[campaign]
dataset = "{dataset}"
nz = 10
interface_window = 0
[parameters]
{parameters}
[optimizer]
steps = {steps}
{extra}
"""
NU_DELTA = """nu = {{ initial = {nu_initial}, bounds = [{nu_low}, 1e-4] }}
delta_deg = {{ initial = 27.0, bounds = [25.0, 28.0] }}"""


def write_twin(folder, sigma):
    """The tiny twin data set in ``folder`` with the stated ``sigma`` (the samples move by
    SIGMA whatever it says: a smaller sigma makes chi2 larger)."""
    folder.mkdir()
    manifest = ['[dataset]\nname = "tiny twin"\nsource = "SYNTHETIC: tests/test_inference.py"\n'
                'synthetic = true\n[scene]\nh = 0.02\nb0 = 0.005\n']
    for theta in (20.0, 23.0):
        # the reconstruction's b, which a campaign with interface_window = 0 fits (simulate's
        # default, the momentum b, differs from it by the grid's error: chi2/dof 35 at nz = 10)
        sol = simulate(Scene.from_degrees(theta, TRUTH["delta_deg"],
                                          rheology=ConstantViscosity(TRUTH["nu"])), nz=NZ,
                       interface="continuous")
        t = np.linspace(0.1, 0.8, 6) * float(sol.t_stop)
        b = np.interp(t, np.asarray(sol.t), np.asarray(sol.b)) + SIGMA * (-1.0) ** np.arange(6)
        (folder / f"b{theta:g}.csv").write_text(
            "t,b\n" + "".join(f"{a:.12g},{c:.12g}\n" for a, c in zip(t, b, strict=True)))
        manifest.append(f'[[interface]]\ntheta_deg = {theta}\nfile = "b{theta:g}.csv"\n'
                        f"sigma = {sigma}\n")
    (folder / "manifest.toml").write_text("".join(manifest))
    return folder


@pytest.fixture(scope="module")
def twin(tmp_path_factory):
    """campaign(name, steps=40, extra='', sigma=SIGMA, nu_low=1e-5, nu_initial=3e-5,
    parameters=None, rheology=None) -> the path of a campaign file on the tiny twin."""
    root = tmp_path_factory.mktemp("twin")
    sets = {}

    def campaign(name, steps=40, extra="", sigma=SIGMA, nu_low=1e-5, nu_initial=3e-5,
                 parameters=None, rheology=None):
        if sigma not in sets:
            sets[sigma] = write_twin(root / f"set{len(sets)}", sigma)
        parameters = parameters or NU_DELTA.format(nu_low=nu_low, nu_initial=nu_initial)
        text = TWIN.format(dataset=sets[sigma], parameters=parameters, steps=steps,
                           extra=extra)
        if rheology:
            text = text.replace("[campaign]", f'[campaign]\nrheology = "{rheology}"')
        path = root / f"{name}.toml"
        path.write_text(text)
        return path
    return campaign


def quiet(message):
    pass


@pytest.fixture(scope="module")
def well_posed(twin):
    return calibrate(load_campaign(twin("well_posed")), log=quiet)


# ---- fits that report what they found --------------------------------------------------------

def test_a_well_posed_twin_has_no_warnings(well_posed):
    r = well_posed
    assert r["converged"] and r["warnings"] == [] and r["uncertainty_meaningful"]
    assert r["uncertainty_scaled"] is None
    assert r["best"]["step"] == r["final"]["step"] == r["steps"]  # the last point is the best
    assert r["best"]["parameters"] == r["parameters"] == r["final"]["parameters"]
    assert r["best"]["misfit"] == r["misfit"]
    assert [m["count"] for m in r["starts"]] == [1] and r["starts"][0]["best"]
    # the moved samples give chi2 about their number (12) less the two fitted parameters
    assert 0.5 < r["reduced_chi2"] < 2.0
    for name, value in TRUTH.items():  # the twin recovers its truth within 3 sigma
        assert abs(r["parameters"][name] - value) < 3.0 * r["uncertainty"][name]


def test_the_grid_check_predicts_the_refit_on_a_grid_twice_as_fine(twin):
    # the tiny twin's data come from nz = 10, so a fit at nz = 10 recovers the truth and the
    # model at nz = 20 disagrees with the data by its own grid error: the check's one
    # Gauss-Newton step must land where a refit at nz = 20 lands. The step's error is second
    # order in the shift (28 sd in delta here, 2% measured); bound 5% of the shift.
    r = calibrate(load_campaign(twin("grid_check", extra="grid_check = true")), log=quiet)
    check = r["grid_check"]
    assert check["nz"] == 2 * NZ
    p = r["parameters"]
    path = twin("grid_check_fine", nu_initial=p["nu"])  # the refit starts at the fit
    path.write_text(path.read_text().replace("nz = 10", "nz = 20").replace(
        "initial = 27.0", f"initial = {p['delta_deg']!r}"))
    refit = calibrate(load_campaign(path), log=quiet)
    assert refit["converged"]
    for name in TRUTH:
        moved = refit["parameters"][name] - p[name]
        assert abs(moved) > 2.0 * r["uncertainty"][name]  # the grid matters here
        assert check["shift"][name] == pytest.approx(moved, rel=0.05)
        assert check["shift_in_sd"][name] == pytest.approx(
            check["shift"][name] / r["uncertainty"][name], rel=1e-12)
    assert any(w.startswith("at nz = 20 the best fit moves") and "the grid (nz = 10)" in w
               for w in r["warnings"])


def test_the_grid_check_step_stays_in_the_box():
    # A linear least-squares problem ||r + J s||^2 whose unconstrained minimum takes the first
    # coordinate below its bound: the step must hold it there and be the box-constrained
    # minimum, checked by the optimality conditions (the others' gradient 0, the held one's
    # gradient pointing out of the box) and by brute force over a grid of the free two.
    # Tolerances: round-off of a 12 x 3 lstsq (1e-12); the brute grid's spacing (0.005).
    rng = np.random.default_rng(3)
    J = rng.normal(size=(12, 3))
    p = np.array([1.0, 0.5, 0.0])
    low, high = np.array([1.0, -1.0, -1.0]), np.array([2.0, 1.0, 1.0])
    r = J @ np.array([0.4, 0.1, -0.2])  # the unconstrained step is -(0.4, 0.1, -0.2)
    shift, held = bounded_step(J, r, p, low, high)
    assert held.tolist() == [True, False, False] and shift[0] == 0.0
    assert np.all(p + shift >= low) and np.all(p + shift <= high)
    gradient = 2.0 * J.T @ (r + J @ shift)
    np.testing.assert_allclose(gradient[1:], 0.0, atol=1e-12)
    assert gradient[0] > 0.0  # lowering s0 (out of the box) is what would still help
    a, c = np.meshgrid(np.linspace(-1.5, 0.5, 401), np.linspace(-1.0, 1.0, 401))
    res = r[:, None] + J[:, 1:] @ np.stack([a.ravel(), c.ravel()])
    k = np.argmin(np.sum(res**2, axis=0))
    assert abs(a.ravel()[k] - shift[1]) <= 0.005 and abs(c.ravel()[k] - shift[2]) <= 0.005
    inside, none = bounded_step(J, r, p + np.array([0.5, 0.0, 0.0]), low, high)
    np.testing.assert_allclose(inside, [-0.4, -0.1, 0.2], atol=1e-12)  # in the box: the plain step
    assert not none.any()


def test_grid_check_must_be_a_boolean(twin):
    with pytest.raises(ValueError, match=r"grid_check = 'yes' must be true or false"):
        load_campaign(twin("grid_check_bad", extra='grid_check = "yes"'))


def test_a_fit_cut_short_says_it_did_not_converge(twin):
    r = calibrate(load_campaign(twin("short", steps=2)), log=quiet)
    assert not r["converged"] and not r["uncertainty_meaningful"]
    assert any(w.startswith("the fit did not converge in 2 steps") and
               "error bars are not meaningful" in w for w in r["warnings"])


@pytest.fixture(scope="module")
def on_bound(twin):
    # the truth nu = 5e-5 lies below the box: the fit ends on nu's lower bound after a restart
    # off it (fit.descend); the corner of the box (nu high, delta low) is the well-posed one's
    return calibrate(load_campaign(twin("on_bound", nu_low=6e-5, nu_initial=8e-5, steps=80)),
                     log=quiet)


def test_a_parameter_on_its_bound_is_named(on_bound, well_posed):
    r = on_bound
    assert r["parameters"]["nu"] == pytest.approx(6e-5, rel=1e-3)
    named = [w for w in r["warnings"] if w.startswith("nu = ")]
    assert len(named) == 1 and "on its lower bound 6e-05 m^2/s" in named[0]
    assert not any("delta_deg =" in w for w in r["warnings"])  # delta is inside its box
    assert not any("bound" in w for w in well_posed["warnings"])


def test_the_best_point_is_kept_when_the_last_is_worse(twin, on_bound):
    # The same fit stopped one step after its restart off the bound, from the middle of nu's
    # range: that last point is far worse than the bound point reached before it.
    restart = next(h["step"] for h in on_bound["history"] if "restart" in h)
    r = calibrate(load_campaign(twin("cut_after_restart", nu_low=6e-5, nu_initial=8e-5,
                                     steps=restart + 1)), log=quiet)
    assert r["final"]["step"] == restart + 1 and r["best"]["step"] == restart
    assert r["final"]["misfit"] > 1.5 * r["best"]["misfit"]
    before = r["history"][restart - 1]
    assert r["parameters"] == before["parameters"] == r["best"]["parameters"]
    # the reported misfit is recomputed at the best point (forward mode) and equals the line
    # search's value there to round-off (1e-9 relative: a sum of 12 squares)
    assert r["misfit"] == pytest.approx(before["misfit"], rel=1e-9)
    assert any(w.startswith(f"the optimiser's last point (step {restart + 1}") and
               "the best is reported" in w for w in r["warnings"])


def test_a_reduced_chi2_above_the_limit_warns_and_scales_the_errors(twin, well_posed):
    # sigma stated as 0.4 of the samples' deviation: chi2 grows 6.25 times, to about 6.6 per dof
    r = calibrate(load_campaign(twin("tight_sigma", sigma=0.4 * SIGMA)), log=quiet)
    assert r["reduced_chi2"] > REDUCED_CHI2_LIMIT
    assert any(w.startswith(f"reduced chi2 = {r['reduced_chi2']:.3g} > 4 (10 degrees of freedom)")
               for w in r["warnings"])
    for name, se in r["uncertainty"].items():
        assert r["uncertainty_scaled"][name] == pytest.approx(
            se * math.sqrt(r["reduced_chi2"]), rel=1e-12)
    assert well_posed["reduced_chi2"] < REDUCED_CHI2_LIMIT


def test_calibrate_prints_its_warnings_on_stderr(twin, tmp_path, capsys, monkeypatch):
    import jaxflow.calibrate.report

    path = twin("short_cli", steps=2)  # the programs of test_a_fit_cut_short_...
    monkeypatch.setattr(jaxflow.calibrate.report, "plot_fit",  # the plot is not under test
                        lambda misfit, record, path: pathlib.Path(path).write_bytes(b"png"))
    assert main(["calibrate", str(path), "--json", str(tmp_path / "r.json"), "--quiet"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert [line for line in err if line.startswith("jaxflow: warning: ")] == [
        f"jaxflow: warning: {w}" for w in json.loads((tmp_path / "r.json").read_text())["warnings"]]
    assert any("did not converge" in line for line in err)


# ---- mu2 > delta by construction -----------------------------------------------------------

OVERLAP = """delta_deg = { initial = 27.0, bounds = [25.0, 28.0] }
mu2_deg = { initial = 29.0, bounds = [24.0, 32.0] }"""


def test_mu2_bounds_independent_of_delta_load_and_fit(twin):
    # mu2 in [24, 32] with delta in [25, 28]: refused before (mu2's lower bound had to exceed
    # every delta allowed); now the fit never visits mu2 <= delta + MU2_GAP_DEG
    campaign = load_campaign(twin("mu_i", steps=3, parameters=OVERLAP, rheology="mu-i"))
    m = Misfit(campaign)
    d, k = m.names.index("delta_deg"), m.names.index("mu2_deg")
    assert m.coupled == (d, k)
    # every x maps inside the box with mu2 >= delta + gap (x of scale 15 reaches where the
    # sigmoid saturates; 1e-9 deg of slack for the round-off of a 30 deg value)
    x = np.random.default_rng(0).normal(scale=15.0, size=(400, 2))
    p = np.array([np.asarray(m.to_physical(jnp.asarray(row))) for row in x])
    assert np.all(p[:, k] - p[:, d] >= MU2_GAP_DEG - 1e-9)
    assert np.all((p[:, d] >= 25.0) & (p[:, d] <= 28.0) & (p[:, k] >= 24.0) & (p[:, k] <= 32.0))
    assert p[:, k].min() < 25.5  # far below delta's upper bound 28, which mu2 had to exceed before
    # the map inverts (|x| <= 10: away from saturation; round-off 1e-9 in x)
    inner = np.clip(x[:50], -10.0, 10.0)
    back = [np.asarray(m.to_unconstrained(np.asarray(m.to_physical(jnp.asarray(row)))))
            for row in inner]
    np.testing.assert_allclose(back, inner, atol=1e-9)
    r = calibrate(campaign, log=quiet)
    assert r["misfit"] < r["initial"]["misfit"]
    for h in r["history"]:
        assert h["parameters"]["mu2_deg"] > h["parameters"]["delta_deg"]


@pytest.mark.parametrize("mu2, fragment", [
    ("mu2_deg = { initial = 24.0, bounds = [20.0, 24.5] }",
     "mu2_deg upper bound 24.5 deg must exceed delta_deg's lower bound 25 deg"),
    ("mu2_deg = { initial = 26.0, bounds = [20.0, 31.0] }",
     "initial mu2_deg 26 deg must exceed delta_deg 27 deg"),
])
def test_a_mu2_box_or_start_wholly_at_or_below_delta_is_refused(twin, mu2, fragment):
    delta = "delta_deg = { initial = 27.0, bounds = [25.0, 28.0] }"
    path = twin("mu_i_bad", parameters=f"{delta}\n{mu2}", rheology="mu-i")
    with pytest.raises(ValueError, match=re.escape(fragment)):
        load_campaign(path)


# ---- several starts --------------------------------------------------------------------------

def test_starts_are_seeded_and_fill_the_box(well_posed, twin):
    m = Misfit(load_campaign(twin("for_starts")))
    a = latin_hypercube(m, 8, 7, 10.0)
    assert np.array_equal(np.asarray(a), np.asarray(latin_hypercube(m, 8, 7, 10.0)))
    assert not np.array_equal(np.asarray(a), np.asarray(latin_hypercube(m, 8, 8, 10.0)))
    u = np.asarray(jax.nn.sigmoid(jnp.asarray(a)))
    for column in u.T:  # one start in each eighth of every parameter's range
        assert sorted(np.floor(column * 8).astype(int)) == list(range(8))


def test_several_starts_report_the_lowest_of_the_minima_they_list(twin, well_posed):
    r = calibrate(load_campaign(twin("starts", extra="starts = 3\nseed = 11")), log=quiet)
    minima = r["starts"]
    assert sum(m["count"] for m in minima) == 3
    assert sorted(s for m in minima for s in m["starts"]) == [1, 2, 3]
    assert [m["best"] for m in minima] == [True] + [False] * (len(minima) - 1)
    assert [m["misfit"] for m in minima] == sorted(m["misfit"] for m in minima)
    assert r["parameters"] == minima[0]["parameters"]
    # this twin has one minimum: every start finds the single-start fit's within 1e-6 of each
    # range, far inside the 1e-3 that makes two ends one minimum
    assert len(minima) == 1 and minima[0]["count"] == 3
    assert r["misfit"] == pytest.approx(well_posed["misfit"], rel=1e-8)
    assert r["seed"] == 11


class Killed(Exception):
    pass


def test_a_run_of_several_starts_killed_in_its_second_resumes_exactly(twin, tmp_path):
    campaign = load_campaign(twin("resume_starts", extra="starts = 2\nseed = 3"))
    whole = calibrate(campaign, json_path=tmp_path / "whole.json", log=quiet)

    def kill_in_the_second_start(message):
        if message.startswith("start 2/2  step    2/"):
            raise Killed

    with pytest.raises(Killed):
        calibrate(campaign, json_path=tmp_path / "part.json", log=kill_in_the_second_start)
    resumed = calibrate(campaign, json_path=tmp_path / "part.json", resume=True, log=quiet)
    # the same float64 steps from the same optimiser state: equal to round-off (1e-12 relative)
    assert [m["starts"] for m in resumed["starts"]] == [m["starts"] for m in whole["starts"]]
    for a, b in zip(resumed["starts"], whole["starts"], strict=True):
        assert a["misfit"] == pytest.approx(b["misfit"], rel=1e-12)
    for name, value in whole["parameters"].items():
        assert resumed["parameters"][name] == pytest.approx(value, rel=1e-12)
    assert not (tmp_path / "part.json.checkpoint.npz").exists()


# ---- profile likelihoods -----------------------------------------------------------------------

TABLE1 = f"""[campaign]
dataset = "{ROOT / 'data' / 'lusso2017'}"
nz = 10
[parameters]
nu = {{ initial = 5e-5, bounds = [1e-6, 2e-4] }}
delta_deg = {{ initial = 26.0, bounds = [24.5, 30.0] }}
[optimizer]
steps = 40
"""


@pytest.fixture(scope="module")
def table1(tmp_path_factory):
    """(record, stderr lines, folder) of `jaxflow profile` on Table 1 at nz = 10, 5 points."""
    import contextlib
    import io

    folder = tmp_path_factory.mktemp("table1")
    (folder / "c.toml").write_text(TABLE1)
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(["profile", str(folder / "c.toml"), "--json", str(folder / "p.json"),
                     "--plot", str(folder / "p.png"), "--points", "5", "--progress"])
    assert code == 0, err.getvalue()
    return json.loads((folder / "p.json").read_text()), err.getvalue().splitlines(), folder


def test_the_profile_record_and_what_the_terminal_says(table1):
    record, err, folder = table1
    assert set(record["profiles"]) == {"nu", "delta_deg"}
    for p in record["profiles"].values():
        assert set(p) == {"values", "chi2", "ci68", "ci95"}
        assert len(p["values"]) in (5, 6) and p["values"] == sorted(p["values"])
    assert {"best", "provenance", "chi2_min", "warnings"} <= set(record)
    assert (folder / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    progress = [line for line in err if line.startswith("jaxflow profile: grid point ")]
    total = sum(len(p["values"]) for p in record["profiles"].values())
    assert len(progress) == total and f"grid point {total}/{total}" in progress[-1]
    assert all("elapsed" in line and "left" in line for line in progress)
    # three stopping times constrain a combination of nu and delta, not each (the fit's warning)
    assert any(w.startswith("the data determine only a combination of nu and delta_deg")
               for w in record["fit"]["warnings"])


def test_an_end_the_data_do_not_bound_is_null(table1):
    record, err, _ = table1
    nu = record["profiles"]["nu"]
    # the lowest nu allowed is within delta chi2 < 1 of the minimum: open below at both levels
    assert nu["chi2"][0] - record["chi2_min"] < 1.0
    assert nu["ci68"][0] is None and nu["ci95"][0] is None
    assert "jaxflow profile: the data do not bound nu below within its bounds" in err
    # bounded above, and delta on both sides: the ends lie between the grid points around them
    assert nu["ci68"][1] is not None and nu["ci68"][1] < nu["ci95"][1]
    d = record["profiles"]["delta_deg"]
    assert d["ci95"][0] < d["ci68"][0] < d["ci68"][1] < d["ci95"][1]
    assert not any("delta_deg" in line and "do not bound" in line for line in err)


def test_the_profile_matches_a_brute_force_minimisation(table1):
    # At each nu of the profile, the minimum over delta by brute force: 32 values across the box,
    # then 32 across the two cells around the best of them (spacing h = 2 * 5.5/31/31 deg).
    # Near its minimum the misfit is a parabola a (delta - delta*)^2 + m, whose grid minimum
    # exceeds m by at most a h^2 / 4 = D / 8, with D the second difference at the grid minimum:
    # the profile (a minimisation in a continuous delta) may lie that far below the brute force,
    # and above it only by the optimiser's tolerance (1e-6 relative of chi2 ~ 4, far above the
    # misfit's round-off and far below the 68% level of 1).
    record, _, folder = table1
    m = Misfit(load_campaign(folder / "c.toml"))
    nu_k = m.names.index("nu")
    batch = jax.jit(jax.vmap(m.value_physical))
    prof = record["profiles"]["nu"]
    for nu, chi2 in zip(prof["values"], prof["chi2"], strict=True):
        def misfits(deltas, nu=nu):
            p = np.zeros((len(deltas), 2))
            p[:, nu_k], p[:, 1 - nu_k] = nu, deltas
            return np.asarray(batch(jnp.asarray(p)))
        coarse = np.linspace(24.5, 30.0, 32)
        j = int(np.argmin(misfits(coarse)))
        fine = np.linspace(coarse[max(j - 1, 0)], coarse[min(j + 1, 31)], 32)
        f = misfits(fine)
        i = int(np.argmin(f))
        if 0 < i < 31:
            slack = (f[i - 1] + f[i + 1] - 2.0 * f[i]) / 8.0
        else:  # the minimum on the box's edge: no parabola, the edge itself is the minimum
            slack = 0.0
        assert f[i] - slack - 1e-9 * f[i] <= chi2 <= f[i] * (1.0 + 1e-6)


@pytest.mark.parametrize("args, fragment", [
    (["--points", "2"], "--points = 2 must be an integer in [3, 1000]"),
    (["--json", "c.toml"], "c.toml"),
])
def test_bad_profile_arguments_exit_2_with_one_line_and_no_output(tmp_path, capsys, monkeypatch,
                                                                  args, fragment):
    # relative paths: a message shortens a long path, and tmp_path's length varies by worker
    monkeypatch.chdir(tmp_path)
    (tmp_path / "c.toml").write_text(TABLE1)
    argv = ["profile", "c.toml", "--json", "p.json", "--plot", "p.png", *args]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("jaxflow profile: error: ") and fragment in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.toml"]
