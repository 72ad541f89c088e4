"""Data sets: a folder with ``manifest.toml`` and two-column CSV files (see data/README.md).

Loading checks everything a digitiser or a typo can get wrong (missing file, header, values out
of any physical range, NaN) and names the file and line. The curve files may come as a digitiser
writes them (:mod:`jaxflow.calibrate.curves`: WebPlotDigitizer exports, other delimiters and
units, points unsorted, doubled or a little past an edge); what was fixed up on the way is kept,
one line per fix-up naming the file, in ``Dataset.notes``, which ``jaxflow calibrate`` prints as
warnings.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import re

import numpy as np

from jaxflow.calibrate.curves import (
    FILE_KEYS,
    MAX_SPEED,
    MAX_TIME,
    curve_format,
    read_curve,
)
from jaxflow.calibrate.tomlcheck import SHOWN, Located, show, show_path
from jaxflow.sources import OPTIONAL_TERMS

SOURCE_PARAMETERS = {p.name: p for term in OPTIONAL_TERMS for p in term.parameters}
SCENE_KEYS = ("h", "b0", "initial_profile", "alpha1", "alpha2", "beta", "alpha3", "g",
              "delta_deg", "nu", "mu2_deg", "I0", "d", "phi", *SOURCE_PARAMETERS)
PROFILES = ("linear", "exponential", "bagnold")
DEFAULT_H, DEFAULT_B0 = 0.02, 0.005  # m: the scene defaults of calibrate.model.DEFAULTS
# A sigma below this fraction of its quantity's range (h, MAX_SPEED, MAX_TIME) weighs a residual
# by more than 1e24: the misfit of a few thousand such residuals still fits a float64, smaller
# ones overflow it (sigma = 1e-300 gave an infinite misfit and NaN parameters)
SIGMA_FLOOR = 1e-12


@dataclasses.dataclass(frozen=True)
class InterfaceObservation:
    """b(t) at one slope [s, m]; ``threshold`` [m/s] if b is defined by a velocity threshold."""

    theta_deg: float
    t: np.ndarray
    b: np.ndarray
    sigma: float
    threshold: float | None
    file: str


@dataclasses.dataclass(frozen=True)
class VelocityObservation:
    """U(Z) at one slope and time [m, m/s]."""

    theta_deg: float
    time: float
    Z: np.ndarray
    U: np.ndarray
    sigma: float
    file: str


@dataclasses.dataclass(frozen=True)
class StoppingTimeObservation:
    theta_deg: float
    value: float
    sigma: float


@dataclasses.dataclass(frozen=True)
class Dataset:
    name: str
    source: str
    synthetic: bool
    scene: dict
    interface: tuple
    velocity: tuple
    stopping_time: tuple
    facts: tuple
    path: str
    #: what loading fixed up in the curve files (sorted, averaged, clipped, converted, another
    #: delimiter), one line each naming the file; empty for files that needed nothing
    notes: tuple = ()

    @property
    def slopes(self):
        return sorted({o.theta_deg for o in (*self.interface, *self.velocity,
                                             *self.stopping_time)})

    @property
    def files(self):
        """The manifest and every CSV it names (absolute paths), each once."""
        folder = pathlib.Path(self.path)
        names = dict.fromkeys(["manifest.toml", *(o.file for o in (*self.interface,
                                                                  *self.velocity))])
        return tuple(str(folder / name) for name in names)

    @property
    def n_observations(self):
        return (sum(len(o.t) for o in self.interface) + sum(len(o.Z) for o in self.velocity)
                + len(self.stopping_time))


def _cut(text, limit=SHOWN):
    return text if len(text) <= limit else text[:limit - 3] + "..."


def check_scene(toml, scene, context, base=None):
    """Validate scene inputs (any of SCENE_KEYS) in ``scene``; return h [m].

    ``base``: the scene inputs that ``scene`` overrides (a data set's [scene] under a campaign's
    [fixed]). Ranges follow jaxflow.scene.validate, so a loaded data set or campaign never fails
    later on a scene input.
    """
    base = base or {}
    toml.check_keys(scene, SCENE_KEYS, context)
    h = toml.number(scene, "h", context, 0.0, 10.0, required=False,
                    default=base.get("h", DEFAULT_H), low_open=True)
    if "b0" in scene:
        toml.number(scene, "b0", context, 0.0, h, high_open=True)
    elif not base.get("b0", DEFAULT_B0) < h:
        b0 = base.get("b0", DEFAULT_B0)
        toml.fail("h", f"h = {h:g} m in {context} leaves no room for the initial static layer "
                  f"b0 = {b0:g} m ({'the data set' if 'b0' in base else 'default'}); valid range "
                  f"({b0:g}, 10] m, or set b0")
    if "initial_profile" in scene and (not isinstance(scene["initial_profile"], str)
                                       or scene["initial_profile"] not in PROFILES):
        toml.fail("initial_profile", f"initial_profile = {show(scene['initial_profile'])} is "
                  f"not one of {', '.join(PROFILES)}")
    for key in ("alpha1", "alpha2", "beta", "alpha3", "g", "nu", "I0", "d"):
        if key in scene:
            toml.number(scene, key, context, 0.0, math.inf, low_open=key != "nu")
    if "phi" in scene:
        toml.number(scene, "phi", context, 0.0, 1.0, low_open=True)  # a volume fraction
    for key in ("delta_deg", "mu2_deg"):
        if key in scene:
            toml.number(scene, key, context, 0.0, 90.0, low_open=True, high_open=True)
    for key, p in SOURCE_PARAMETERS.items():
        if key in scene:
            toml.number(scene, key, context, *p.bounds, low_open=p.low_open,
                        high_open=p.high_open)
    return h


def load_dataset(folder) -> Dataset:
    """Read and validate a data set folder; raise ValueError naming the file and line."""
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise ValueError(f"{show_path(folder)}: data set folder not found")
    toml = Located(folder / "manifest.toml")
    doc = toml.data
    toml.check_keys(doc, ("dataset", "scene", "interface", "velocity", "stopping_time", "fact"),
                    "manifest.toml")
    head = doc.get("dataset")
    if not isinstance(head, dict):
        toml.fail("dataset", "manifest.toml needs a [dataset] table with name, source, synthetic")
    toml.check_keys(head, ("name", "source", "synthetic", "description", "generator"),
                    "[dataset]")
    for key in ("name", "source"):
        if not isinstance(head.get(key), str) or not head[key].strip():
            toml.fail(key if key in head else "dataset",
                      f"[dataset] needs a non-empty '{key}' string")
    if not isinstance(head.get("synthetic"), bool):
        toml.fail("synthetic" if "synthetic" in head else "dataset",
                  "[dataset] needs 'synthetic = true' or 'synthetic = false'")

    scene = dict(toml.table(doc, "scene", "manifest.toml"))
    h = check_scene(toml, scene, "[scene]")

    def entries(kind):
        items = doc.get(kind, [])
        if not isinstance(items, list):
            toml.fail(kind, f"'{kind}' must be an array of tables [[{kind}]]")
        for k, item in enumerate(items):
            if not isinstance(item, dict):
                toml.fail(kind, f"'{kind}' entry {k + 1} must be a table [[{kind}]], found "
                          f"{show(item)}")
        return items

    interface, velocity, stops, notes = [], [], [], []
    for k, item in enumerate(entries("interface")):
        at = _nth_table_line(toml, "interface", k)
        toml.check_keys(item, ("theta_deg", "file", "sigma", "threshold", *FILE_KEYS),
                        "[[interface]]", at)
        theta = toml.number(item, "theta_deg", "[[interface]]", 0.0, 90.0, low_open=True,
                            high_open=True, after=at)
        sigma = toml.number(item, "sigma", "[[interface]]", 0.0, h, low_open=True, after=at)
        _check_sigma(toml, sigma, "[[interface]]", h, "m", at)
        threshold = toml.number(item, "threshold", "[[interface]]", 0.0, MAX_SPEED,
                                required=False, low_open=True, after=at)
        fmt = curve_format(toml, item, "interface", at)
        curve = read_curve(_file(toml, folder, item, "interface", at), fmt, h)
        t, b = curve.x, curve.y
        notes += curve.notes
        interface.append(InterfaceObservation(theta, t, b, sigma, threshold, item["file"]))
    for k, item in enumerate(entries("velocity")):
        at = _nth_table_line(toml, "velocity", k)
        toml.check_keys(item, ("theta_deg", "time", "file", "sigma", *FILE_KEYS),
                        "[[velocity]]", at)
        theta = toml.number(item, "theta_deg", "[[velocity]]", 0.0, 90.0, low_open=True,
                            high_open=True, after=at)
        time = toml.number(item, "time", "[[velocity]]", 0.0, MAX_TIME, after=at)
        sigma = toml.number(item, "sigma", "[[velocity]]", 0.0, MAX_SPEED, low_open=True,
                            after=at)
        _check_sigma(toml, sigma, "[[velocity]]", MAX_SPEED, "m/s", at)
        fmt = curve_format(toml, item, "velocity", at)
        curve = read_curve(_file(toml, folder, item, "velocity", at), fmt, h)
        Z, U = curve.x, curve.y
        notes += curve.notes
        velocity.append(VelocityObservation(theta, time, Z, U, sigma, item["file"]))
    for k, item in enumerate(entries("stopping_time")):
        at = _nth_table_line(toml, "stopping_time", k)
        toml.check_keys(item, ("theta_deg", "value", "sigma", "location"), "[[stopping_time]]",
                        at)
        theta = toml.number(item, "theta_deg", "[[stopping_time]]", 0.0, 90.0, low_open=True,
                            high_open=True, after=at)
        value = toml.number(item, "value", "[[stopping_time]]", 0.0, MAX_TIME, low_open=True,
                            after=at)
        sigma = toml.number(item, "sigma", "[[stopping_time]]", 0.0, MAX_TIME, low_open=True,
                            after=at)
        _check_sigma(toml, sigma, "[[stopping_time]]", MAX_TIME, "s", at)
        stops.append(StoppingTimeObservation(theta, value, sigma))
    facts = tuple(entries("fact"))
    for k, item in enumerate(facts):
        toml.check_keys(item, ("quantity", "value", "unit", "location"), "[[fact]]",
                        _nth_table_line(toml, "fact", k))
    if not (interface or velocity or stops):
        toml.fail("dataset", "the data set has no [[interface]], [[velocity]] or "
                  "[[stopping_time]] observation")
    return Dataset(name=head["name"], source=head["source"], synthetic=head["synthetic"],
                   scene=scene, interface=tuple(interface), velocity=tuple(velocity),
                   stopping_time=tuple(stops), facts=facts, path=str(folder),
                   notes=tuple(notes))


def _check_sigma(toml, sigma, context, scale, unit, at):
    if sigma < SIGMA_FLOOR * scale:
        toml.fail("sigma", f"sigma = {sigma:g} in {context} is out of range: its weight "
                  f"1/sigma^2 overflows the misfit; valid range [{SIGMA_FLOOR * scale:g}, "
                  f"{scale:g}] {unit}", at)


def _nth_table_line(toml, kind, k):
    """0-based index of the line holding the k-th [[kind]] header (errors are looked up after)."""
    header = re.compile(rf"^\s*\[\[\s*{kind}\s*\]\]\s*(#.*)?$")
    headers = [i for i, line in enumerate(toml.lines) if header.match(line)]
    return headers[k] if k < len(headers) else 0


def _file(toml, folder, item, kind, at):
    """The CSV named by an entry; a missing one is reported at its 'file' line of the manifest."""
    name = item.get("file")
    if not isinstance(name, str) or not name:
        toml.fail(kind, f"[[{kind}]] needs a 'file' naming its CSV", at)
    path = folder / name
    try:  # resolved, symlinks too: a data set reads only its own folder
        inside = path.resolve().is_relative_to(folder.resolve())
    except (OSError, RuntimeError, ValueError):  # a loop, a NUL: not found below
        inside = True
    if not inside:
        toml.fail("file", f"file = {show(name)} leads outside the data set folder "
                  f"{show_path(folder)}; keep the CSV files in it", at)
    if not path.is_file():
        toml.fail("file", f"file = {show(name)}: {show_path(path)}: file not found", at)
    return path
