"""Digitised curves as they come: plain CSV or WebPlotDigitizer exports, in declared units.

One curve file gives one observed curve, b(t) or U(Z), or a measured source S(t) (``jaxflow
simulate --source-file``), as two columns. What a digitiser leaves
behind is fixed up, and every fix-up is reported as one line naming the file (``Curve.notes``):
columns separated by semicolons, tabs or spaces (decimal commas with semicolons or tabs), units
other than SI (converted), points out of order (sorted by t or Z), several points at one t or Z
(averaged), and points past a physical edge by at most OVERSHOOT of its range (clipped to it).
Anything else is a one-line ValueError naming the file, the line, the quantity, its value and the
valid range. The manifest keys that describe a file (format, dataset, columns, units) are read by
:func:`curve_format`; data/README.md gives the rules for users.
"""

from __future__ import annotations

import csv
import dataclasses
import decimal
import difflib
import math
import pathlib
import re

import numpy as np

from jaxflow.calibrate.tomlcheck import read_text, show, show_path

MAX_TIME = 1000.0  # s: anything later is out of range
MAX_SPEED = 50.0  # m/s: likewise
MAX_SOURCE = 1e3  # m/s^2: 100 g, a generous bound (eq. 14 gives at most a few g)
# Digitiser clicks land a pixel or two past an axis or the curve's end: on a plot of the
# physical range, 2% is 10 pixels of a 500-pixel axis, more than a careful click misses by
# and less than a unit mistake (10x at least) would give
OVERSHOOT = 0.02
EXCERPT = 30  # characters of a data file quoted in a message: enough to see a wrong header

#: The columns of each kind of curve, the abscissa (the sort key) first, as a file has them
#: by default.
COLUMNS = {"interface": ("t", "b"), "velocity": ("Z", "U"), "source": ("t", "S")}
FORMATS = ("csv", "wpd")
KIND_OF = {"t": "time", "b": "length", "Z": "length", "U": "speed", "S": "acceleration"}
#: The power of ten of each unit in the SI unit (the first): 10^k of the unit make one SI unit.
#: A value is converted on its decimal text, one rounding from the digits typed to the double
#: (0.45 cm is the double nearest 0.0045 m; 0.45 / 100 in floats is 0.0045000000000000005).
UNITS = {"time": {"s": 0, "ms": 3}, "length": {"m": 0, "cm": 2, "mm": 3},
         "speed": {"m/s": 0, "cm/s": 2, "mm/s": 3}, "acceleration": {"m/s^2": 0}}
SI = {kind: next(iter(table)) for kind, table in UNITS.items()}
#: Manifest keys of an [[interface]] or [[velocity]] entry that describe its file.
FILE_KEYS = ("format", "dataset", "columns", "units")
DELIMITERS = {"\t": "tabs", ";": "semicolons", ",": "commas"}
# a power-of-ten shift of a decimal is exact with enough digits: the one rounding is to the float
_EXACT = decimal.Context(prec=decimal.MAX_PREC, Emax=decimal.MAX_EMAX, Emin=decimal.MIN_EMIN)


@dataclasses.dataclass(frozen=True)
class CurveFormat:
    """How to read one curve file: ``columns`` in file order (None: the default, or the header
    of a plain file), ``units`` as ((quantity, unit), ...) for the columns not in SI."""

    kind: str
    format: str = "csv"
    dataset: str | None = None
    columns: tuple | None = None
    units: tuple = ()

    def unit(self, quantity):
        return dict(self.units).get(quantity, SI[KIND_OF[quantity]])


@dataclasses.dataclass(frozen=True)
class Curve:
    """The abscissa ``x`` (t [s] or Z [m]) increasing strictly, the ordinate ``y`` (b [m] or
    U [m/s]), and the fix-ups made on the way, one line each naming the file."""

    x: np.ndarray
    y: np.ndarray
    notes: tuple


def curve_format(toml, item, kind, at=0) -> CurveFormat:
    """The file keys of a manifest entry (see FILE_KEYS), checked at their manifest line."""
    context = f"[[{kind}]]"
    valid = COLUMNS[kind]
    fmt = item.get("format", "csv")
    if fmt not in FORMATS:
        toml.fail("format", f"format = {show(fmt)} in {context} is not one of: "
                  f"{', '.join(FORMATS)}", at)
    dataset = item.get("dataset")
    if dataset is not None:
        if not isinstance(dataset, str) or not dataset.strip():
            toml.fail("dataset", f"dataset = {show(dataset)} in {context} must be a dataset "
                      "name (a non-empty string)", at)
        if fmt != "wpd":
            toml.fail("dataset", f"dataset = {show(dataset)} in {context} picks a dataset of a "
                      "WebPlotDigitizer export: it needs format = \"wpd\"", at)
        dataset = dataset.strip()
    columns = item.get("columns")
    if columns is not None:
        names = columns if isinstance(columns, list) else [columns]
        canonical = {name.lower(): name for name in valid}
        if not all(isinstance(n, str) and n.lower() in canonical for n in names):
            bad = next(n for n in names if not (isinstance(n, str) and n.lower() in canonical))
            toml.fail("columns", f"columns = {show(columns)} in {context}: {show(bad)} is not a "
                      f"column of {kind} data; valid names: {', '.join(valid)}", at)
        columns = tuple(canonical[n.lower()] for n in names)
        if sorted(columns) != sorted(valid):
            toml.fail("columns", f"columns = {show(item['columns'])} in {context} must name "
                      f"{' and '.join(valid)} once each, x first: e.g. "
                      f"[\"{valid[1]}\", \"{valid[0]}\"]", at)
    units = item.get("units", {})
    if not isinstance(units, dict):
        toml.fail("units", f"units = {show(units)} in {context} must be a table, e.g. "
                  f"units = {{ {valid[1]} = \"{next(iter(UNITS[KIND_OF[valid[1]]]))}\" }}", at)
    given = []
    for quantity, unit in units.items():
        if quantity not in valid:
            hint = difflib.get_close_matches(quantity, valid, n=1)
            toml.fail("units", f"units key {show(quantity)} in {context} is not a column of "
                      f"{kind} data" + (f"; did you mean '{hint[0]}'?" if hint
                                        else f"; valid keys: {', '.join(valid)}"), at)
        choices = UNITS[KIND_OF[quantity]]
        if not isinstance(unit, str) or unit not in choices:
            toml.fail("units", f"units.{quantity} = {show(unit)} in {context} is not a "
                      f"{KIND_OF[quantity]} unit; valid: {', '.join(choices)}", at)
        if unit != SI[KIND_OF[quantity]]:
            given.append((quantity, unit))
    return CurveFormat(kind=kind, format=fmt, dataset=dataset, columns=columns,
                       units=tuple(sorted(given)))


def read_curve(path, fmt: CurveFormat, h) -> Curve:
    """Read, check and fix up one curve file; ``h`` [m] bounds b and Z (unused for a source).
    See the module doc."""
    path = pathlib.Path(path)
    name = show_path(path)
    lines = _content_lines(read_text(path))
    if not lines:
        raise ValueError(f"{name}: empty file: no {','.join(COLUMNS[fmt.kind])} rows")
    delimiter = _delimiter(lines)
    table = [(number, _cells(line, delimiter, name, number), line) for number, line in lines]
    if fmt.format == "wpd":
        columns, points, label = _wpd_points(table, fmt, name)
    else:
        columns, points, label = _plain_points(table, fmt, name)

    def where(line=None):  # what a note names: the file, the line, the dataset
        return f"{name}{'' if line is None else f':{line}'}{label}"

    notes = []
    decimal_comma = delimiter in ("\t", ";") and any(
        "," in cell for _, *cells in points for cell in cells)
    if delimiter != ",":
        notes.append(f"{where()}: columns separated by {DELIMITERS.get(delimiter, 'spaces')}"
                     + (", decimal commas read as decimal points" if decimal_comma else ""))
    lines_, values = _numbers(points, columns, fmt, h, name, decimal_comma)
    converted = [f"{q} from {fmt.unit(q)}" for q in columns if fmt.unit(q) != SI[KIND_OF[q]]]
    if converted:
        notes.append(f"{where()}: converted {' and '.join(converted)} to SI")
    x_name, y_name = COLUMNS[fmt.kind]
    x, y = values[x_name], values[y_name]
    for q, v in ((x_name, x), (y_name, y)):
        notes += _check_range(q, v, lines_, fmt, h, name, where)
    return _sorted_and_merged(x, y, lines_, fmt, where, notes)


def _content_lines(text):
    """(1-based number, stripped text) of the lines that are neither blank nor # comments."""
    # universal newlines, as open() reads text: a line break in any editor is one here too
    out = []
    for number, raw in enumerate(re.split(r"\r\n|\r|\n", text), start=1):
        line = raw.strip()
        if line and not line.startswith("#"):
            out.append((number, line))
    return out


def _delimiter(lines):
    """The candidate found on the most lines (ties: tab, then semicolon, then comma); None for
    whitespace. Counting lines, not characters, keeps a semicolon-file's decimal commas and a
    dataset name holding a semicolon from deciding it."""
    counts = {d: sum(d in line for _, line in lines) for d in DELIMITERS}
    best = max(counts, key=lambda d: counts[d])  # the first of equal counts: DELIMITERS order
    return best if counts[best] else None


def _cells(line, delimiter, name, number):
    if delimiter is None:
        return line.split()
    try:
        row = next(csv.reader([line], delimiter=delimiter, skipinitialspace=True))
    except csv.Error as err:
        raise ValueError(f"{name}:{number}: cannot split into columns: {err}") from None
    return [c.strip() for c in row]


def _is_number(cell):
    """Whether a cell reads as a number (with a decimal comma or point): a header has none."""
    try:
        float(cell.replace(",", "."))
    except ValueError:
        return False
    return True


def _plain_points(table, fmt, name):
    """(columns in file order, [(line, cell, cell)], label) of a plain two-column file."""
    valid = COLUMNS[fmt.kind]
    expected = fmt.columns or valid
    number, first, raw = table[0]
    body = table
    columns = expected
    if not any(_is_number(c) for c in first):  # a header: it names the columns
        found = tuple(c.lower() for c in first)
        if found == tuple(c.lower() for c in expected):
            columns = expected
        elif fmt.columns is None and sorted(found) == sorted(c.lower() for c in valid):
            columns = tuple(next(v for v in valid if v.lower() == c) for c in found)
        else:
            shown = show(raw, EXCERPT)
            raise ValueError(f"{name}:{number}: header must be '{','.join(expected)}', found "
                             f"{shown}; valid column names: {', '.join(valid)} (or no header "
                             "line)")
        body = table[1:]
        if not body:
            raise ValueError(f"{name}: no data rows after the header")
    return columns, _pairs(body, name), ""


def _pairs(rows, name):
    """[(line, cell, cell)] of rows that must hold two values each."""
    points = []
    for number, cells, _ in rows:
        if len(cells) != 2:
            raise ValueError(f"{name}:{number}: expected 2 values, found {len(cells)}")
        points.append((number, *cells))
    return points


def _wpd_points(table, fmt, name):
    """(columns, [(line, cell, cell)], label) of a WebPlotDigitizer export, either layout:
    the single-dataset one (x,y rows, no header) or "export all datasets" (a row of names each
    followed by an empty cell, a row X,Y,X,Y,..., then ragged rows)."""
    columns = fmt.columns or COLUMNS[fmt.kind]
    number, first, _ = table[0]
    # the X,Y row tells the layouts apart: dataset names may be numbers ("22,,24,")
    labelled = len(table) > 1 and _xy_labels(table[1][1]) is not None
    if not labelled and all(_is_number(c) or not c for c in first):
        if fmt.dataset is not None:
            raise ValueError(f"{name}:{number}: dataset = {show(fmt.dataset)} is given but this "
                             "is a single-dataset WebPlotDigitizer export (no header rows); "
                             "remove 'dataset' or export all datasets")
        return columns, _pairs(table, name), ""
    names, k = _pick_dataset(table, fmt, name)
    points = []
    for number, cells, _ in table[2:]:
        while cells and not cells[-1]:
            cells = cells[:-1]
        if len(cells) > 2 * len(names):
            raise ValueError(f"{name}:{number}: {len(cells)} values, more than the "
                             f"{2 * len(names)} columns of {len(names)} datasets")
        pair = (cells + ["", ""])[2 * k: 2 * k + 2]
        if not any(pair):
            continue  # this dataset has fewer points than the longest one
        if not all(pair):
            given, empty = (columns if pair[0] else columns[::-1])
            raise ValueError(f"{name}:{number}: dataset {show(names[k])} has {given} but no "
                             f"{empty} on this row")
        points.append((number, *pair))
    if not points:
        raise ValueError(f"{name}: dataset {show(names[k])} has no points")
    return columns, points, f" (dataset {show(names[k])})"


def _pick_dataset(table, fmt, name):
    """(dataset names, index of the one the manifest picks) of an all-datasets export."""
    n1, first, raw1 = table[0]
    if len(table) < 2:
        raise ValueError(f"{name}:{n1}: {show(raw1, EXCERPT)} is not a row of numbers, and a "
                         "WebPlotDigitizer all-datasets export has a second header row X,Y,...: "
                         "there is none")
    n2, labels, raw2 = table[1]
    pairs = _xy_labels(labels)
    if pairs is None:
        raise ValueError(f"{name}:{n2}: expected 'X,Y' for each dataset of a WebPlotDigitizer "
                         f"all-datasets export (an XY plot), found {show(raw2, EXCERPT)}")
    cells = list(first)
    while len(cells) > 2 * pairs and not cells[-1]:
        cells = cells[:-1]
    if len(cells) > 2 * pairs or any(cells[2 * i + 1] for i in range(len(cells) // 2)):
        raise ValueError(f"{name}:{n1}: the row of dataset names does not line up with the "
                         f"{pairs} X,Y pairs of line {n2} (a name with the column separator in "
                         "it? rename the dataset in WebPlotDigitizer)")
    names = [(cells + [""] * 2 * pairs)[2 * i] for i in range(pairs)]
    listed = ", ".join(show(n) for n in names)
    if fmt.dataset is None:
        if pairs == 1:
            return names, 0
        raise ValueError(f"{name}:{n1}: {pairs} datasets in this export ({listed}); pick one with "
                         "dataset = \"NAME\" in the manifest")
    found = [i for i, n in enumerate(names) if n == fmt.dataset]
    if not found:
        hint = difflib.get_close_matches(fmt.dataset, names, n=1)
        raise ValueError(f"{name}:{n1}: dataset = {show(fmt.dataset)} is not in this export; its "
                         f"datasets: {listed}" + (f"; did you mean {show(hint[0])}?" if hint
                                                  else ""))
    if len(found) > 1:
        raise ValueError(f"{name}:{n1}: {len(found)} datasets are named {show(fmt.dataset)}; "
                         "rename them apart in WebPlotDigitizer")
    return names, found[0]


def _xy_labels(cells):
    """The number of X,Y pairs of a row "X,Y,X,Y,..." (trailing empty cells allowed), else None."""
    while cells and not cells[-1]:
        cells = cells[:-1]
    pairs = len(cells) // 2
    if not cells or len(cells) % 2 or any(
            (cells[2 * i].upper(), cells[2 * i + 1].upper()) != ("X", "Y") for i in range(pairs)):
        return None
    return pairs


def _numbers(points, columns, fmt, h, name, decimal_comma):
    """(line numbers, {quantity: SI values}) of the points; each value a finite number."""
    lines = np.array([p[0] for p in points], dtype=int)
    values = {}
    for j, q in enumerate(columns):
        k = UNITS[KIND_OF[q]][fmt.unit(q)]
        per = 10.0**k
        out = np.empty(len(points))
        for i, p in enumerate(points):
            cell = p[1 + j]
            text = cell.replace(",", ".") if decimal_comma else cell
            try:
                v = float(text)
            except ValueError:
                raise ValueError(f"{name}:{p[0]}: {q} = {show(cell, EXCERPT)} is not a "
                                 "number") from None
            if not math.isfinite(v):
                lo, hi = _valid_range(q, h)
                raise ValueError(f"{name}:{p[0]}: {q} = {_cut(cell)} is not finite; valid range "
                                 f"[{lo * per:g}, {hi * per:g}] {fmt.unit(q)}")
            out[i] = v if k == 0 else float(decimal.Decimal(text).scaleb(-k, _EXACT))
        values[q] = out
    return lines, values


def _cut(text, limit=EXCERPT):
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _valid_range(q, h):
    """[lo, hi] of a quantity in SI; h [m] bounds b and Z."""
    if KIND_OF[q] == "length":
        return 0.0, h
    if q == "t":
        return 0.0, MAX_TIME
    if q == "S":
        return -MAX_SOURCE, MAX_SOURCE
    return -MAX_SPEED, MAX_SPEED


def _check_range(q, v, lines, fmt, h, name, where):
    """Notes for the values of ``q`` clipped to their edge; ValueError for one beyond the slack.

    b and Z may pass 0 or h by OVERSHOOT h; t may precede 0 by OVERSHOOT times the file's last
    time; U, S and late times have no physical edge to snap to, only a plausible range.
    """
    unit = fmt.unit(q)
    per = 10.0**UNITS[KIND_OF[q]][unit]
    lo, hi = _valid_range(q, h)
    if KIND_OF[q] == "length":
        slack_lo = slack_hi = OVERSHOOT * h
        of = f"h = {h * per:g} {unit}"
    elif q == "t":
        last = float(v.max())
        slack_lo, slack_hi = OVERSHOOT * max(last, 0.0), 0.0
        of = f"the last time, {last * per:g} {unit}"
    else:
        slack_lo = slack_hi = 0.0
        of = ""
    notes = []
    for i in range(len(v)):
        below, above = lo - v[i], v[i] - hi
        if below <= 0 and above <= 0:
            continue
        by, slack, edge = (below, slack_lo, lo) if below > 0 else (above, slack_hi, hi)
        side = ("before" if q == "t" else "below") if below > 0 else "above"
        shown = f"{v[i] * per:g} {unit}"
        if by > slack:
            beyond = (f", {side} {edge * per:g} {unit} by {by * per:g} {unit}: more than the "
                      f"{OVERSHOOT:.0%} of {of} ({slack * per:g} {unit}) that is clipped"
                      if slack > 0 else "")
            raise ValueError(f"{name}:{lines[i]}: {q} = {shown} is outside the valid range "
                             f"[{lo * per:g}, {hi * per:g}] {unit}{beyond}")
        share = by / (slack / OVERSHOOT)
        notes.append(f"{where(lines[i])}: {q} = {shown} is {side} {edge * per:g} {unit} by "
                     f"{by * per:.3g} {unit} ({share:.2%} of {of}): clipped to "
                     f"{edge * per:g} {unit}")
        v[i] = edge
    return notes


def _sorted_and_merged(x, y, lines, fmt, where, notes):
    """Sort by x (stable) and average the y of equal x, noting both."""
    x_name, y_name = COLUMNS[fmt.kind]
    ux, uy = fmt.unit(x_name), fmt.unit(y_name)
    px, py = (10.0**UNITS[KIND_OF[q]][fmt.unit(q)] for q in (x_name, y_name))
    back = np.flatnonzero(np.diff(x) < 0)
    if back.size:
        i = back[0] + 1
        notes.append(f"{where()}: points sorted by increasing {x_name} ({back.size} of {x.size} "
                     f"out of order, first at line {lines[i]}: {x_name} = {x[i] * px:g} {ux} "
                     f"after {x[i - 1] * px:g} {ux})")
        order = np.argsort(x, kind="stable")
        x, y, lines = x[order], y[order], lines[order]
    starts = np.flatnonzero(np.concatenate([[True], np.diff(x) > 0]))
    if starts.size < x.size:
        ends = np.append(starts[1:], x.size)
        merged = np.array([y[a:b].mean() for a, b in zip(starts, ends, strict=True)])
        for a, b, m in zip(starts, ends, merged, strict=True):
            if b - a > 1:
                each = ", ".join(f"{value * py:g}" for value in y[a:b])
                on = ", ".join(str(n) for n in sorted(lines[a:b]))
                notes.append(f"{where()}: {b - a} points at {x_name} = {x[a] * px:g} {ux} (lines "
                             f"{on}): {y_name} averaged to {m * py:.6g} {uy} (from {each})")
        x, y = x[starts], merged
    return Curve(x=x, y=y, notes=tuple(notes))
