"""Model comparison (jaxflow compare) and what to measure next (jaxflow design), on the paper's
Table 1 stopping times at nz = 10 (cheap runs whose compiled programs the tests share).

The design's prediction is checked against a fit: a synthetic data set made of the model's own
values at the best fit, for the three stopping times and for the candidate b(t), is fitted, and
the Gauss-Newton sd that the fit reports (through the loader, the fit and its uncertainty) is the
predicted one.
"""

import json
import math
import pathlib

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SMALL_CAMPAIGN as CAMPAIGN

from jaxflow.calibrate import Misfit, calibrate, load_campaign
from jaxflow.calibrate.design import design, load_candidates
from jaxflow.cli import main

ROOT = pathlib.Path(__file__).resolve().parents[1]
NU_DELTA = ("nu = { initial = 1e-5, bounds = [1e-6, 2e-4] }\n"
            "delta_deg = { initial = 25.5, bounds = [24.5, 30.0] }")
CANDIDATES = """[[candidate]]
name = "b at 22"
kind = "interface"
theta_deg = 22.0
sigma = 1e-4
times = [0.1, 0.3, 0.5, 0.7]

[[candidate]]
name = "U at 22"
kind = "velocity"
theta_deg = 22.0
sigma = 0.01
time = 0.25
depths = [0.008, 0.012, 0.016]

[[candidate]]
name = "stop at 20"
kind = "stopping_time"
theta_deg = 20.0
sigma = 0.1
"""


def write(folder, name, parameters=NU_DELTA, fixed="", dataset=None):
    path = folder / name
    path.write_text(CAMPAIGN.format(dataset=dataset or ROOT / "data" / "lusso2017",
                                    parameters=parameters, fixed=fixed))
    return path


@pytest.fixture(scope="module")
def table1(tmp_path_factory):
    folder = tmp_path_factory.mktemp("table1")
    campaign = load_campaign(write(folder, "c.toml"))
    (folder / "cand.toml").write_text(CANDIDATES)
    fit = calibrate(campaign, log=lambda msg: None)
    return folder, campaign, fit


def test_compare_criteria_and_table(table1, tmp_path, capsys):
    """AIC = chi2 + 2k and BIC = chi2 + k ln n from each model's own fit (to round-off: the
    same numbers added), the table on stdout, the record's keys."""
    folder, _, fit = table1
    one = write(tmp_path, "delta_only.toml",
                parameters="delta_deg = { initial = 25.5, bounds = [24.5, 30.0] }",
                fixed="nu = 1e-7")
    out = tmp_path / "cmp.json"
    assert main(["compare", str(folder / "c.toml"), str(one), "--json", str(out),
                 "--quiet"]) == 0
    record = json.loads(out.read_text())
    assert set(record["provenance"]) == {"version", "command", "jax_version", "devices", "inputs",
                                         "timestamp"}  # every JSON the CLI writes (issue 14)
    two, single = record["models"]
    assert (two["k"], single["k"], two["n"], two["dof"]) == (2, 1, 3, 1)
    assert math.isclose(two["chi2"], fit["misfit"], rel_tol=1e-12)
    for m in record["models"]:
        assert math.isclose(m["aic"], m["chi2"] + 2 * m["k"], rel_tol=1e-12)
        assert math.isclose(m["bic"], m["chi2"] + m["k"] * math.log(3), rel_tol=1e-12)
    assert min(m["delta_aic"] for m in record["models"]) == 0.0
    shown = capsys.readouterr().out
    assert "AIC" in shown and "delta_only" in shown and "lowest AIC" in shown


def test_compare_refuses_other_data_sets(table1, tmp_path, capsys):
    folder, _, _ = table1
    other = write(tmp_path, "twin.toml", dataset=ROOT / "data" / "synthetic" / "constant_nu",
                  parameters="delta_deg = { initial = 26.5, bounds = [25.0, 28.0] }")
    assert main(["compare", str(folder / "c.toml"), str(other)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "models are compared on one data set" in err[0]


def test_design_ranks_and_predicts_the_fit(table1, tmp_path):
    """The ranking is sorted by gain and its gains are log det ratios (> 0: information only
    adds); the predicted sd of adding b(t) at 22 deg is the sd a fit of data that include it
    reports, to 1e-3 relative (the two Jacobians are taken at points that differ by the fit's
    convergence tolerance, and a Jacobian of the weighted residuals moves by far less than that
    over such a step)."""
    folder, campaign, fit = table1
    candidates = load_candidates(folder / "cand.toml")
    record = design(campaign, candidates, pick=2, fit=fit)
    gains = [r["gain"] for r in record["ranking"]]
    assert gains == sorted(gains, reverse=True) and min(gains) > 0.0
    assert len(record["greedy"]) == 2 and record["greedy"][0] == record["ranking"][0]
    predicted = next(r for r in record["ranking"] if r["candidate"] == "b at 22")["predicted_sd"]

    # the model's own values at the best fit, as data: the residuals of the check's own campaign
    # with b = 0 at the candidate's times (the same plans, so the same steps; b as the campaign
    # compares it, with its default windows, whose widths follow the model, not the data)
    best = jnp.asarray([fit["parameters"][n] for n in campaign.names])
    data = tmp_path / "data"
    data.mkdir()
    start = "\n".join(f"{n} = {{ initial = {fit['parameters'][n]!r}, bounds = {bounds} }}"
                      for n, bounds in (("nu", "[1e-6, 2e-4]"), ("delta_deg", "[24.5, 30.0]")))

    def check(b, stops):
        (data / "b22.csv").write_text("t,b\n" + "".join(
            f"{float(t)!r},{float(v)!r}\n" for t, v in zip(candidates[0].times, b, strict=True)))
        (data / "manifest.toml").write_text(
            '[dataset]\nname = "design check"\nsource = "SYNTHETIC: tests/test_design.py"\n'
            "synthetic = true\n[scene]\nh = 0.02\nb0 = 0.005\n"
            + "".join(f"[[stopping_time]]\ntheta_deg = {th}\nvalue = {float(v)!r}\nsigma = 0.1\n"
                      for th, v in zip((19.0, 22.0, 24.0), stops, strict=True))
            + '[[interface]]\ntheta_deg = 22.0\nfile = "b22.csv"\nsigma = 0.0001\n')
        return load_campaign(write(tmp_path, "check.toml", parameters=start, dataset=data))

    stops = np.array([0.94, 1.3, 3.3])
    r = np.asarray(Misfit(check(np.zeros(4), stops)).residuals_physical(best))
    b, stops = r[1:5] * 1e-4, stops + r[[0, 5, 6]] * 0.1  # slopes 19, 22 (b, then its stop), 24
    start = "\n".join(f"{n} = {{ initial = {fit['parameters'][n]!r}, bounds = {bounds} }}"
                      for n, bounds in (("nu", "[1e-6, 2e-4]"), ("delta_deg", "[24.5, 30.0]")))
    refit = calibrate(check(b, stops), log=lambda msg: None)
    assert refit["misfit"] < 1e-12  # the data are the model's values at the start
    for n in campaign.names:
        assert math.isclose(refit["uncertainty"][n], predicted[n], rel_tol=1e-3), (n, refit,
                                                                                   predicted)


@pytest.mark.parametrize("text, message", [
    ("[[candidate]]\nname = \"a\"\nkind = \"pressure\"\ntheta_deg = 22.0\nsigma = 0.1\n",
     "kind = 'pressure' is not one of: interface, velocity, stopping_time"),
    ("[[candidate]]\nname = \"a\"\nkind = \"interface\"\ntheta_deg = 22.0\nsigma = 0.1\n"
     "times = []\n", "times = [] must be a non-empty list"),
    ("[[candidate]]\nname = \"a\"\nkind = \"velocity\"\ntheta_deg = 22.0\nsigma = 0.1\n"
     "time = 0.2\ndepths = [0.01]\ntimes = [1.0]\n", "times"),
    ("[[candidate]]\nname = \"a\"\nkind = \"stopping_time\"\ntheta_deg = 22.0\nsigma = 0.0\n",
     "sigma"),
    ("[[candidate]]\nkind = \"stopping_time\"\ntheta_deg = 22.0\nsigma = 0.1\n", "needs a name"),
])
def test_bad_candidates_are_refused_in_one_line(tmp_path, text, message):
    path = tmp_path / "cand.toml"
    path.write_text(text)
    with pytest.raises(ValueError) as err:
        load_candidates(path)
    assert message in str(err.value) and "\n" not in str(err.value)
    assert str(path) in str(err.value)


def test_design_command_line_record(table1, tmp_path, capsys):
    """jaxflow design from a fit record: the record's contract (ranking best first, each with
    candidate, gain, predicted_sd per parameter; the greedy pick) and one line per candidate."""
    folder, campaign, fit = table1
    (tmp_path / "fit.json").write_text(json.dumps(fit))
    out = tmp_path / "d.json"
    assert main(["design", str(folder / "c.toml"), "--candidates", str(folder / "cand.toml"),
                 "--json", str(out), "--from", str(tmp_path / "fit.json"), "--pick", "2",
                 "--quiet"]) == 0
    record = json.loads(out.read_text())
    assert set(record["provenance"]) == {"version", "command", "jax_version", "devices", "inputs",
                                         "timestamp"}  # every JSON the CLI writes (issue 14)
    assert [set(r) for r in record["ranking"]] == [{"candidate", "gain", "predicted_sd"}] * 3
    assert all(set(r["predicted_sd"]) == set(campaign.names) for r in record["ranking"])
    assert [r["candidate"] for r in record["greedy"]][0] == record["ranking"][0]["candidate"]
    assert len(capsys.readouterr().out.strip().splitlines()) == 3


@pytest.mark.parametrize("pick", ["0", "4"])
def test_design_bad_pick_exits_2(table1, tmp_path, capsys, pick):
    folder, _, _ = table1
    assert main(["design", str(folder / "c.toml"), "--candidates", str(folder / "cand.toml"),
                 "--json", str(tmp_path / "d.json"), "--pick", pick]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--pick" in err[0] and "[1, 3]" in err[0]
    assert not (tmp_path / "d.json").exists()
