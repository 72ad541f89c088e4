"""Do the constant-nu twin's error bars hold the truth as often as they claim? (issue 13)

The committed twin (``data/synthetic/constant_nu``, noise seed 20170412) fitted by
``calibration/twin_constant.toml`` puts delta more than 2 sigma below its true 26 deg, and the
posterior's 90% interval of delta misses it. This script separates what the reference that made
the data, the grid that fits them and the noise each do:

1. the twin's reference: the data without noise made by the moving-interface scheme at nY = 400
   (the release before) and at nY = 1600 (the committed data), fitted at nz = 100 and 400: the
   reference's own error is a bias every fit inherits;
2. the committed data, without noise and with the committed noise, fitted at nz = 100, 200, 400
   comparing b at the data times (``interface_window = 0``, "window 0") and at nz = 100 with
   ``interface_window = 1.5`` (as ``calibration/twin_constant.toml``): the grid's share and the
   noise's share;
3. ``N`` fresh noise draws (seeds 1..N, everything else as ``data/synthetic/generate.py``), each
   fitted at nz = 100 with windows 0 and 1.5 (the committed campaign's): how often the 90%
   Gauss-Newton interval (estimate +- 1.645 sd) holds the truth, per parameter. The posterior's
   sd is within 5% of Gauss-Newton's on this twin (``calibration/README.md``), so this is the
   posterior's coverage too, to that accuracy.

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


def make_data(out, seed, ny=None):
    """The constant-nu twin with noise seed ``seed`` (None: no noise) in ``out``/constant_nu, made
    at the generator's nY (or at ``ny``)."""
    spec = dict(generate.SETS["constant_nu"])
    spec["seed"] = 0 if seed is None else seed
    spec["nz"] = spec["nz"] if ny is None else ny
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
    ny = generate.SETS["constant_nu"]["nz"]
    ways = (("nz = 100, window 0", 100, 0.0), ("nz = 200, window 0", 200, 0.0),
            ("nz = 400, window 0", 400, 0.0), ("nz = 100, window 1.5", 100, 1.5))
    drawn = ("nz = 100, window 0", "nz = 100, window 1.5")
    out = {"meta": dict(command=f"python benchmarks/twin_coverage.py {n}", jax=jax.__version__,
                        machine=platform.platform(), truth=TRUTH, draws=n, reference_ny=ny)}

    def show(label, way, r):
        print(f"{label:34s} {way:34s} nu {r['nu']['value']:.5e} ({r['nu']['pull']:+.2f} sd)"
              f"  delta {r['delta_deg']['value']:.4f} ({r['delta_deg']['pull']:+.2f} sd)  "
              f"({time.time() - started:.0f} s)", file=sys.stderr, flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        work = pathlib.Path(tmp)
        references = {}
        for level in (400, ny):
            folder = work / f"quiet{level}"
            folder.mkdir()
            references[level] = make_data(folder, None, ny=level)
        quiet = "without noise"
        out["reference"] = {}
        for level, data in references.items():
            out["reference"][f"nY = {level}"] = {}
            for way, nz, window in ways[:3:2]:  # nz = 100, 400, window 0
                r = fit(work, data, nz, window)
                out["reference"][f"nY = {level}"][way] = r
                show(f"{quiet}, nY = {level}", way, r)
        committed = ROOT / "data" / "synthetic" / "constant_nu"
        for label, data in ((quiet, references[ny]), ("committed noise (seed 20170412)",
                                                       committed)):
            out[label] = {}
            for way, nz, window in ways:
                known = out["reference"][f"nY = {ny}"].get(way) if data != committed else None
                out[label][way] = known or fit(work, data, nz, window)
                show(label, way, out[label][way])
        draws = {way: [] for way in drawn}
        for seed in range(1, n + 1):
            folder = work / f"seed{seed}"
            folder.mkdir()
            data = make_data(folder, seed)
            for way, nz, window in ways:
                if way not in drawn:
                    continue
                draws[way].append(dict(seed=seed, **fit(work, data, nz, window)))
                show(f"seed {seed}", way, draws[way][-1])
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

    def cells(r):
        return (f"{r['nu']['value']:.5e} ({r['nu']['pull']:+.2f}) | "
                f"{r['delta_deg']['value']:.4f} ({r['delta_deg']['pull']:+.2f}) | "
                f"{r['reduced_chi2']:.3g} |")

    def binomial_90(k, m):  # the chance of k or fewer of m when each holds with 0.9
        return sum(math.comb(m, j) * 0.9**j * 0.1 ** (m - j) for j in range(k + 1))

    lines = ["# The constant-nu twin: reference, grid, noise and the coverage of its error bars",
             "", f"Generated by `{out['meta']['command']}` ({out['meta']['wall_time_s']:.0f} s, "
             f"JAX {jax.__version__}); the method is in the script's docstring. All data "
             f"SYNTHETIC (moving-interface scheme, nY = {ny} for the committed data, truth nu = "
             "5e-5 m^2/s, delta = 26 deg). Estimates: value (its distance from the truth in "
             "Gauss-Newton sd).", "",
             "## The reference that made the data", "",
             "The data without noise, made at two resolutions of the moving-interface scheme.", "",
             "| reference | fit | nu [m^2/s] | delta [deg] | reduced chi2 |",
             "| --- | --- | --- | --- | --- |"]
    for level, per in out["reference"].items():
        lines += [f"| {level} | {way} | {cells(r)}" for way, r in per.items()]
    lines += ["", "## The committed data, fitted four ways", "",
              "| data | fit | nu [m^2/s] | delta [deg] | reduced chi2 |",
              "| --- | --- | --- | --- | --- |"]
    for label in ("without noise", "committed noise (seed 20170412)"):
        lines += [f"| {label} | {way} | {cells(out[label][way])}" for way, _, _ in ways]
    lines += ["", f"## {n} fresh noise draws (seeds 1..{n})", "",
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
