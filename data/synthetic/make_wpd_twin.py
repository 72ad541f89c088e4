"""Make data/synthetic/wpd_twin: SYNTHETIC curves written as WebPlotDigitizer (WPD) exports.

    python data/synthetic/make_wpd_twin.py

The truth is a jaxflow simulation: constant viscosity nu = 3e-5 m^2/s, delta = 26.5 deg, by the
moving-interface reference scheme (section 4.1, nY = 400, dt_max = 2e-5 s), independent of the
projection scheme that calibrates; h = 0.02 m, b0 = 0.005 m, linear initial profile
alpha1 = 70 1/s; slopes 19, 22 and 24 deg. Gaussian noise from numpy's default_rng(SEED):
sigma_b = 1e-4 m on b, sigma_U = 0.01 m/s on U, none on the abscissa (t or Z: where the click
is, the curve's value there plus the noise).

Each curve is "clicked" as a person digitises a plot in WPD: at irregular abscissae, on a pixel
grid of half a pixel (WPD's zoomed cursor), the pixel then mapped to data by the axis
calibration (a non-round pixel scale, so the values carry all of a double's digits as WPD's
do), and written with JavaScript's number-to-text rule. The files are exactly as WPD writes them
(the "View Data" download, ", " between columns, points in click order, no header; and
"Export all data", a row of dataset names each followed by an empty cell, a row X,Y,..., ragged
rows, "," between columns), renamed from WPD's default names:

- interface_22deg.csv, single-dataset export of b(t) at 22 deg, t in s, b in mm: clicked left
  to right, then three missed points added at the end (out of order), one pixel column
  clicked twice (two points at one t), and the first click 3 ms left of the t = 0 axis (clipped
  to 0 on loading);
- interfaces_19_24deg.csv, all-datasets export of b(t) at 19 and 24 deg (t in s, b in mm), 18
  and 26 points (ragged);
- velocity_22deg.csv, all-datasets export of two U(Z) profiles at 22 deg, U on the x axis
  [cm/s], Z on the y axis [mm] (columns = ["U", "Z"]), 15 and 11 points; the later profile
  clicked from the free surface down, and its top click 0.2 mm above h (clipped to h).
"""

from __future__ import annotations

import pathlib

import numpy as np

import jaxflow as jf

HERE = pathlib.Path(__file__).resolve().parent
FOLDER = HERE / "wpd_twin"
SEED = 20170414
NU, DELTA_DEG = 3e-5, 26.5
H, B0 = 0.02, 0.005
SIGMA_B, SIGMA_U = 1e-4, 0.01
NZ, DT_MAX = 400, 2e-5
PROFILE_TIMES = (0.2, 0.5)  # fractions of the 22 deg stopping time, rounded to 0.01 s
LABEL = ("SYNTHETIC wpd_twin: made by data/synthetic/make_wpd_twin.py, not experimental")


def js_number(v):
    """``String(v)`` in JavaScript, as WPD writes a number: the shortest digits that read back
    as the same double, positional for 1e-6 <= |v| < 1e21, else like 1.5e-7."""
    v = float(v)
    if v == 0.0:
        return "0"
    if 1e-6 <= abs(v) < 1e21:
        return np.format_float_positional(v, unique=True, trim="-")
    text = np.format_float_scientific(v, unique=True, trim="-", exp_digits=1)
    return text if "e-" in text or "e+" in text else text.replace("e", "e+")


class Axis:
    """One calibrated plot axis: data = lo + (pixel - p_lo) (hi - lo) / (p_hi - p_lo)."""

    def __init__(self, lo, hi, p_lo, p_hi):
        self.lo, self.hi, self.p_lo, self.p_hi = lo, hi, p_lo, p_hi

    def click(self, value):
        """The data value of the half-pixel nearest to ``value``."""
        pixel = self.p_lo + (value - self.lo) * (self.p_hi - self.p_lo) / (self.hi - self.lo)
        pixel = np.round(2.0 * pixel) / 2.0
        return self.lo + (pixel - self.p_lo) * (self.hi - self.lo) / (self.p_hi - self.p_lo)


def run(theta, snapshots=()):
    scene = jf.Scene.from_degrees(theta, DELTA_DEG, h=H, b0=B0,
                                  rheology=jf.ConstantViscosity(NU))
    return jf.simulate(scene, scheme="moving-interface", nz=NZ, dt_max=DT_MAX,
                       snapshots=tuple(snapshots))


def b_curve(rng, sol, n, t_axis, b_axis, lead=0.0):
    """n clicks along b(t) from t = lead (may be < 0) to 0.9 t_stop: (t [s], b [mm]) in order."""
    t_stop = float(sol.t_stop)
    spacing = 0.9 * t_stop / (n - 1)
    t = np.linspace(0.0, 0.9 * t_stop, n) + rng.uniform(-0.3, 0.3, n) * spacing
    t[0], t[-1] = lead, 0.9 * t_stop
    t = t_axis.click(t)
    b = np.interp(np.maximum(t, 0.0), np.asarray(sol.t), np.asarray(sol.b))
    b = b + SIGMA_B * rng.normal(size=n)
    return t, b_axis.click(1e3 * b)


def u_profile(rng, sol, k, n, u_axis, z_axis, top=H):
    """n clicks along U(Z) of snapshot k from Z = 0 to ``top`` (> h: past the free surface):
    (U [cm/s], Z [mm]) from the bed up."""
    jitter = np.concatenate([[0.0], rng.uniform(-0.3, 0.3, n - 2), [0.0]])  # ends on 0, top
    Z = np.linspace(0.0, top, n) + jitter * top / (n - 1)
    Z = z_axis.click(1e3 * Z) / 1e3
    Zc = np.concatenate([[0.0], np.asarray(sol.Z), [H]])
    U = np.asarray(sol.U)[k]
    Uc = np.concatenate([[0.0], U, U[-1:]])
    u = np.interp(np.minimum(Z, H), Zc, Uc) + SIGMA_U * rng.normal(size=n)
    return u_axis.click(1e2 * u), 1e3 * Z


def single_export(path, xs, ys):
    """WPD "View Data" download, its defaults: raw (click) order, ", " between columns."""
    path.write_text("".join(f"{js_number(x)}, {js_number(y)}\n"
                            for x, y in zip(xs, ys, strict=True)))


def all_export(path, datasets):
    """WPD "Export all data": names row, X,Y row, then row i holds point i of every dataset."""
    header = ",".join(f"{name}," for name, _, _ in datasets)  # "A,,B,": each name, then ""
    labels = ",".join("X,Y" for _ in datasets)
    rows = []
    for i in range(max(len(xs) for _, xs, _ in datasets)):
        cells = []
        for _, xs, ys in datasets:
            cells += [js_number(xs[i]), js_number(ys[i])] if i < len(xs) else ["", ""]
        rows.append(",".join(cells))
    path.write_text("\n".join([header, labels, *rows]) + "\n")


def main():
    rng = np.random.default_rng(SEED)
    FOLDER.mkdir(exist_ok=True)
    # b(t) plots: t axis 0..1.4 s over 700 px, b axis 0..20 mm over 400 px (image y points
    # down: the pixel grows as b falls), calibration clicks off the image's round numbers
    t_axis = Axis(0.0, 1.4, 61.5, 763.25)
    b_axis = Axis(0.0, 20.0, 472.75, 71.5)

    sol22 = run(22.0)
    t_stop22 = float(sol22.t_stop)
    times = tuple(round(f * t_stop22, 2) for f in PROFILE_TIMES)
    sol22 = run(22.0, snapshots=times)
    t, b = b_curve(rng, sol22, 24, t_axis, b_axis, lead=-0.003)
    # click order: left to right, three missed points added at the end, one pixel column
    # clicked twice
    order = [i for i in range(t.size) if i not in (5, 12, 19)] + [12, 5, 19]
    again = 9
    b_again = b_axis.click(1e3 * (np.interp(t[again], np.asarray(sol22.t), np.asarray(sol22.b))
                                  + SIGMA_B * rng.normal()))
    xs = [*t[order[:again + 1]], t[again], *t[order[again + 1:]]]
    ys = [*b[order[:again + 1]], b_again, *b[order[again + 1:]]]
    single_export(FOLDER / "interface_22deg.csv", xs, ys)

    curves = []
    for theta, n in ((19.0, 18), (24.0, 26)):
        t, b = b_curve(rng, run(theta), n, t_axis, b_axis)
        curves.append((f"{theta:g} deg", t, b))
    all_export(FOLDER / "interfaces_19_24deg.csv", curves)

    # U(Z) plot: U axis 0..80 cm/s over 640 px, Z axis 0..20 mm over 500 px
    u_axis = Axis(0.0, 80.0, 80.25, 721.5)
    z_axis = Axis(0.0, 20.0, 553.5, 52.75)
    early = u_profile(rng, sol22, 0, 15, u_axis, z_axis)
    late_u, late_z = u_profile(rng, sol22, 1, 11, u_axis, z_axis, top=H + 2e-4)
    profiles = [(f"t = {times[0]:g} s", *early), (f"t = {times[1]:g} s", late_u[::-1],
                                                   late_z[::-1])]
    all_export(FOLDER / "velocity_22deg.csv", profiles)
    write_manifest(times)
    print(f"wrote {FOLDER}")


def write_manifest(times):
    entry = ('[[interface]]\ntheta_deg = {theta}\nfile = "{file}"\nformat = "wpd"\n{dataset}'
             'units = {{ b = "mm" }}\nsigma = {sigma}   # m\n')
    entries = [entry.format(theta=22.0, file="interface_22deg.csv", dataset="", sigma=SIGMA_B)]
    entries += [entry.format(theta=theta, file="interfaces_19_24deg.csv", sigma=SIGMA_B,
                             dataset=f'dataset = "{theta:g} deg"\n') for theta in (19.0, 24.0)]
    entries += [f'[[velocity]]\ntheta_deg = 22.0\ntime = {ts}   # s\nfile = "velocity_22deg.csv"\n'
                f'format = "wpd"\ndataset = "t = {ts:g} s"\ncolumns = ["U", "Z"]\n'
                f'units = {{ U = "cm/s", Z = "mm" }}\nsigma = {SIGMA_U}   # m/s\n'
                for ts in times]
    manifest = (
        f"# {LABEL}.\n"
        "# The CSV files are WebPlotDigitizer exports as the tool writes them (see the script);\n"
        "# the manifest's own numbers (sigma, time) are SI whatever the files' units.\n"
        "[dataset]\n"
        'name = "synthetic-wpd-twin"\n'
        f'source = "SYNTHETIC: moving-interface scheme at {NZ} cells, truth nu = {NU:g} m^2/s, '
        f"delta_deg = {DELTA_DEG:g}, Gaussian noise sigma_b = {SIGMA_B} m, sigma_U = {SIGMA_U} "
        f'm/s, numpy default_rng seed {SEED}, written as WebPlotDigitizer exports"\n'
        "synthetic = true\n"
        'generator = "data/synthetic/make_wpd_twin.py"\n\n'
        f'[scene]\nh = {H}\nb0 = {B0}\ninitial_profile = "linear"\nalpha1 = 70.0\n\n'
        + "\n".join(entries))
    (FOLDER / "manifest.toml").write_text(manifest)


if __name__ == "__main__":
    main()
