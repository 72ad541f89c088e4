"""Do the constant-nu twin's error bars hold the truth as often as they claim? (issue 13)

The committed twin (``data/synthetic/constant_nu``, noise seed 20170412) fitted by
``calibration/twin_constant.toml`` at nz = 100 puts delta 3.5 sigma below its true 26 deg, and the
posterior's 90% interval of delta misses it. This script separates what the grid does from what
the noise does:

1. the same data without noise (the moving-interface curves alone), fitted at nz = 100 and 400,
   and at nz = 100 with ``interface_window = 1.5``: the grid's share of the offset;
2. the committed noisy data fitted the same three ways;
3. ``N`` fresh noise draws (seeds 1..N, everything else as ``data/synthetic/generate.py``), each
   fitted at nz = 100 with and without ``interface_window = 1.5``: how often the 90% Gauss-Newton
   interval (estimate +- 1.645 sd) holds the truth, per parameter. The posterior's sd is within 5%
   of Gauss-Newton's on this twin (``calibration/README.md``), so this is the posterior's
   coverage too, to that accuracy.

    python benchmarks/twin_coverage.py [N]     # N = 20 by default, as in the committed report;
                                               # writes docs/twin_coverage.md and .json

All data here are SYNTHETIC and made in a temporary folder; nothing in ``data/`` is touched.
"""

from __future__ import annotations

import json
import math
import pathlib
import platform
import sys
import tempfile
import time

import jax
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "data" / "synthetic"))

import generate  # noqa: E402  (data/synthetic/generate.py: the twin's own generator)

from jaxflow.calibrate import calibrate, load_campaign  # noqa: E402

TRUTH = {"nu": 5e-5, "delta_deg": 26.0}
Z90 = 1.6448536269514722  # the two-sided 90% quantile of a standard normal
CAMPAIGN = """[campaign]
dataset = "{dataset}"
rheology = "constant"
scheme = "projection"
nz = {nz}
interface_window = {window}

[parameters]
nu = {{ initial = 4.985e-5, bounds = [5e-6, 2e-4] }}
delta_deg = {{ initial = 25.99, bounds = [25.0, 30.0] }}

[optimizer]
steps = 40
"""


def make_data(out, seed):
    """The constant-nu twin with noise seed ``seed`` (None: no noise) in ``out``/constant_nu."""
    spec = dict(generate.SETS["constant_nu"])
    spec["seed"] = 0 if seed is None else seed
    generate.make("constant_nu", **spec, out=out, noise=seed is not None)
    return out / "constant_nu"


def fit(work, dataset, nz, window):
    path = work / f"fit_{nz}_{window}.toml"
    path.write_text(CAMPAIGN.format(dataset=dataset, nz=nz, window=window))
    record = calibrate(load_campaign(path), log=lambda msg: None)
    value, sd = record["parameters"], record["uncertainty"]
    return {name: dict(value=value[name], sd=sd[name], pull=(value[name] - TRUTH[name]) / sd[name])
            for name in TRUTH} | {"reduced_chi2": record["reduced_chi2"],
                                  "converged": record["converged"]}


def main():
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 20
    jax.config.update("jax_enable_x64", True)
    started = time.time()
    ways = (("nz = 100", 100, 0.0), ("nz = 400", 400, 0.0),
            ("nz = 100, interface_window = 1.5", 100, 1.5))
    out = {"meta": dict(command=f"python benchmarks/twin_coverage.py {n}", jax=jax.__version__,
                        machine=platform.platform(), truth=TRUTH, draws=n)}
    with tempfile.TemporaryDirectory() as tmp:
        work = pathlib.Path(tmp)
        quiet = work / "quiet"
        quiet.mkdir()
        clean = make_data(quiet, None)
        committed = ROOT / "data" / "synthetic" / "constant_nu"
        for label, data in (("without noise", clean), ("committed noise (seed 20170412)",
                                                       committed)):
            out[label] = {}
            for way, nz, window in ways:
                out[label][way] = fit(work, data, nz, window)
                r = out[label][way]
                print(f"{label:32s} {way:34s} nu {r['nu']['value']:.5e} ({r['nu']['pull']:+.2f} sd)"
                      f"  delta {r['delta_deg']['value']:.4f} ({r['delta_deg']['pull']:+.2f} sd)",
                      file=sys.stderr, flush=True)
        draws = {way: [] for way, nz, _ in ways if nz == 100}
        for seed in range(1, n + 1):
            folder = work / f"seed{seed}"
            folder.mkdir()
            data = make_data(folder, seed)
            for way, nz, window in ways:
                if nz != 100:
                    continue
                draws[way].append(dict(seed=seed, **fit(work, data, nz, window)))
                r = draws[way][-1]
                print(f"seed {seed:3d} {way:34s} pulls nu {r['nu']['pull']:+.2f}, delta "
                      f"{r['delta_deg']['pull']:+.2f}  ({time.time() - started:.0f} s)",
                      file=sys.stderr, flush=True)
    out["draws"] = draws
    summary = {}
    for way, rows in draws.items():
        summary[way] = {}
        for name in TRUTH:
            pulls = np.array([r[name]["pull"] for r in rows])
            held = int(np.sum(np.abs(pulls) <= Z90))
            summary[way][name] = dict(held=held, of=len(rows), mean_pull=float(pulls.mean()),
                                      sd_pull=float(pulls.std(ddof=1)))
    out["coverage"] = summary
    out["meta"]["wall_time_s"] = time.time() - started
    (ROOT / "docs" / "twin_coverage.json").write_text(json.dumps(out, indent=1) + "\n")

    def row(label, way):
        r = out[label][way]
        return (f"| {label} | {way} | {r['nu']['value']:.5e} ({r['nu']['pull']:+.2f}) | "
                f"{r['delta_deg']['value']:.4f} ({r['delta_deg']['pull']:+.2f}) | "
                f"{r['reduced_chi2']:.3g} |")

    def binomial_90(k, m):  # the chance of k or fewer of m when each holds with 0.9
        return sum(math.comb(m, j) * 0.9**j * 0.1 ** (m - j) for j in range(k + 1))

    lines = ["# The constant-nu twin: grid, noise and the coverage of its error bars", "",
             f"Generated by `{out['meta']['command']}` ({out['meta']['wall_time_s']:.0f} s, JAX "
             f"{jax.__version__}); the method is in the script's docstring. All data SYNTHETIC "
             "(moving-interface scheme, nY = 400, truth nu = 5e-5 m^2/s, delta = 26 deg).", "",
             "## One data set, three ways of fitting it", "",
             "Estimate (its distance from the truth in Gauss-Newton sd).", "",
             "| data | fit | nu [m^2/s] | delta [deg] | reduced chi2 |",
             "| --- | --- | --- | --- | --- |"]
    for label in ("without noise", "committed noise (seed 20170412)"):
        lines += [row(label, way) for way, _, _ in ways]
    lines += ["", f"## {n} fresh noise draws (seeds 1..{n}), fitted at nz = 100", "",
              "How many 90% intervals (estimate +- 1.645 sd) hold the truth; the pulls "
              "(estimate - truth) / sd should have mean 0 and sd 1. P(k or fewer): the chance "
              "of holding it k times or fewer out of N if the intervals were exact.", "",
              "| fit | parameter | held | mean pull | sd of pulls | P(k or fewer) |",
              "| --- | --- | --- | --- | --- | --- |"]
    for way, per in summary.items():
        for name, s in per.items():
            lines.append(f"| {way} | {name} | {s['held']} / {s['of']} | {s['mean_pull']:+.2f} | "
                         f"{s['sd_pull']:.2f} | {binomial_90(s['held'], s['of']):.2f} |")
    (ROOT / "docs" / "twin_coverage.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
