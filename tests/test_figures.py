"""What `jaxflow figures` draws: Figure 13's exponents stated from the runs that are drawn, time
axes that end a little after the stop. Cheap: few, coarse runs (the full set is timed in
docs/warm_start.md and made by tests/test_readme.py only as its Table 1)."""

import math
import types

import numpy as np
import pytest

from jaxflow import figures


def test_power_law_exponent_of_an_exact_power_law():
    nu = np.geomspace(1e-5, 1e-3, 7)
    p, se = figures.power_law_exponent(nu, 3.0 * nu**0.25)
    # an exact power law: the least-squares slope is 1/4 to round-off of logs of order 10
    # (1e-12 is a thousand ulps of them), and its standard error vanishes to the same
    assert p == pytest.approx(0.25, abs=1e-12) and se < 1e-12
    assert figures.power_law_exponent(nu[:2], nu[:2] ** 0.25)[1] is None  # no dof for an error


def test_the_error_of_the_exponent_is_the_scatter_about_the_line():
    nu = np.geomspace(1e-5, 1e-3, 5)
    wobble = np.array([1.0, -1.0, 0.0, 1.0, -1.0]) * 0.01
    p, se = figures.power_law_exponent(nu, nu**0.25 * np.exp(wobble))
    x = np.log(nu)
    residual = wobble - np.polyval(np.polyfit(x, wobble, 1), x)  # what the line cannot take
    expected = math.sqrt(np.sum(residual**2) / 3 / np.sum((x - x.mean()) ** 2))
    assert se == pytest.approx(expected, rel=1e-9)  # the textbook formula; round-off only
    assert se > 0


def test_figure_13_states_the_exponents_it_draws(tmp_path, monkeypatch):
    drawn = {}
    save = figures._save

    def keep_legend(fig, out, name):
        drawn[name] = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
        return save(fig, out, name)

    monkeypatch.setattr(figures, "_save", keep_legend)
    record = figures.figure_13(tmp_path, nz=20, nus=(1e-5, 1e-4, 1e-3))
    assert set(record["exponents"]) == {"19", "22", "24"}
    for theta, label in zip(("19", "22", "24"), drawn["figure13"], strict=True):
        e = record["exponents"][theta]
        assert e["p"] == record[theta]["exponent_1e-5_1e-3"]
        assert label == f"θ = {theta}°: t0 − t ∝ ν^p, p = {e['p']:.3f} ± {e['stderr']:.3f}"
        assert 0.0 < e["p"] < 1.0  # viscosity shortens the run, less than in proportion to nu


def run(t_stop, t_end=3.0):
    return types.SimpleNamespace(t_stop=t_stop, t=np.linspace(0.0, t_end, 5))


def test_time_axes_end_a_little_after_the_last_stop_shown():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    figures._time_axis(ax, [run(0.5), run(0.8)], shown=(0.9,))  # an experimental stop at 0.9 s
    assert ax.get_xlim() == pytest.approx((0.0, 0.9 * (1 + figures.AFTER_STOP)), abs=1e-15)
    figures._time_axis(ax, [run(0.5), run(float("inf"))])  # one never stops: the whole run
    assert ax.get_xlim() == pytest.approx((0.0, 3.0), abs=1e-15)
    plt.close(fig)


@pytest.mark.parametrize("value, error, shown", [
    (26.50018420294566, 0.004019735822786298, "26.5002 ± 0.0040"),  # wpd_twin's delta
    (3.037814318526722e-05, 1.959000436778431e-07, "3.038e-05 ± 2.0e-07"),  # and its nu
    (25.0, 0.28, "25.00 ± 0.28"),
    (1e-5, 1e-5, "1.0e-05 ± 1.0e-05"),  # an error as large as the value
    (28.0044, None, "28"),  # no error (a singular J^T J): the value alone, 4 digits
    (28.0044, float("inf"), "28"),
])
def test_a_fitted_value_is_shown_with_its_error_to_matching_digits(value, error, shown):
    from jaxflow.calibrate.report import with_error

    assert with_error(value, error) == shown
