"""Digitised data as it comes (issue 14): WebPlotDigitizer exports, delimiters, units, fix-ups.

The WPD fixtures are written as WebPlotDigitizer 4 writes them (its source,
javascript/widgets/dataTable.js and javascript/services/dataExport.js): the "View Data"
download has no header, ", " between columns and the points in click order; "Export all data"
has a row of dataset names each followed by an empty cell ("A,,B,"), a row "X,Y,X,Y", then row i
holding point i of every dataset, empty cells where a dataset has no point i. Numbers are
JavaScript's String(double): all the digits a double needs.
"""

import pathlib

import numpy as np
import pytest

from jaxflow.calibrate import calibrate, load_campaign, load_dataset
from jaxflow.cli import main

ROOT = pathlib.Path(__file__).resolve().parents[1]
TWIN = ROOT / "data" / "synthetic" / "wpd_twin"

HEAD = """[dataset]
name = "t"
source = "test"
synthetic = true
[scene]
h = 0.02
"""
INTERFACE = """[[interface]]
theta_deg = 22.0
file = "b.csv"
sigma = 1e-4
"""
VELOCITY = """[[velocity]]
theta_deg = 22.0
time = 0.39
file = "u.csv"
sigma = 0.01
"""

# b(t) at one slope, t in s, b in mm, as the "View Data" download writes it: click order (the
# 4th click went back to t = 0.05), the 5th click on the same pixel column as the 2nd
SINGLE = """0.0012468827930174563, 5.0124610591900315
0.1037406483790524, 4.1744548286604365
0.2029925187032419, 4.523364485981308
0.05236907730673317, 4.610591900311526
0.1037406483790524, 4.2242990654205605
0.3017456359102244, 5.548286604361371
"""
# two U(Z) profiles, U on the x axis [cm/s], Z on the y axis [mm], of 4 and 3 points
ALL = """t = 0.16 s,,t = 0.39 s,
X,Y,X,Y
0.2494802494802495,0,0.42411642411642414,1.837244133799301
11.650727650727651,8.627059410883675,15.642411642411643,11.80229655516725
42.03742203742204,13.040439340988517,44.28274428274428,19.9900149775337
73.97089397089397,19.9900149775337,,
"""


def write_set(folder, entries, files):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "manifest.toml").write_text(HEAD + entries)
    for name, text in files.items():
        (folder / name).write_bytes(text.encode())
    return folder


def load(tmp_path, entries, files):
    return load_dataset(write_set(tmp_path / "set", entries, files))


def error(tmp_path, entries, files):
    """The one-line ValueError message of loading the set."""
    with pytest.raises(ValueError) as info:
        load(tmp_path, entries, files)
    message = str(info.value)
    assert len(message.splitlines()) == 1 and type(info.value) is ValueError, message
    return message


def column(text, k):
    """Column k of the rows of a single-dataset export, as floats."""
    return np.array([float(line.split(",")[k]) for line in text.splitlines()])


# ---- the two layouts --------------------------------------------------------------------------

def test_single_dataset_export_is_sorted_averaged_and_converted(tmp_path):
    d = load(tmp_path, INTERFACE + 'format = "wpd"\nunits = { b = "mm" }\n', {"b.csv": SINGLE})
    o = d.interface[0]
    t = column(SINGLE, 0)
    b = np.array([float(line.split(",")[1].strip() + "e-3") for line in SINGLE.splitlines()])
    # exact: mm to m on the decimal text, sorting moves floats, the mean of two as computed here
    np.testing.assert_array_equal(o.t, [t[0], t[3], t[1], t[2], t[5]])
    np.testing.assert_array_equal(o.b, [b[0], b[3], np.mean([b[1], b[4]]), b[2], b[5]])
    folder = tmp_path / "set"
    assert d.notes == (
        f"{folder / 'b.csv'}: converted b from mm to SI",
        f"{folder / 'b.csv'}: points sorted by increasing t (1 of 6 out of order, first at "
        "line 4: t = 0.0523691 s after 0.202993 s)",
        f"{folder / 'b.csv'}: 2 points at t = 0.103741 s (lines 2, 5): b averaged to 4.19938 "
        "mm (from 4.17445, 4.2243)",
    )


def test_all_datasets_export_picks_each_dataset_ragged_rows_and_all(tmp_path):
    entry = VELOCITY + 'format = "wpd"\ncolumns = ["U", "Z"]\nunits = { U = "cm/s", Z = "mm" }\n'
    early = entry.replace("time = 0.39", "time = 0.16") + 'dataset = "t = 0.16 s"\n'
    late = entry + 'dataset = "t = 0.39 s"\n'
    d = load(tmp_path, early + late, {"u.csv": ALL})
    rows = [line.split(",") for line in ALL.splitlines()[2:]]
    for o, k, n in zip(d.velocity, (0, 2), (4, 3), strict=True):
        U = np.array([float(r[k] + "e-2") for r in rows[:n]])  # cm/s, on the decimal text
        Z = np.array([float(r[k + 1] + "e-3") for r in rows[:n]])  # mm
        np.testing.assert_array_equal(o.Z, Z)  # already in increasing Z: nothing moved
        np.testing.assert_array_equal(o.U, U)
    assert d.notes == tuple(
        f"{tmp_path / 'set' / 'u.csv'} (dataset '{name}'): converted U from cm/s and Z from mm "
        "to SI" for name in ("t = 0.16 s", "t = 0.39 s"))


def test_datasets_named_by_numbers_are_still_an_all_datasets_export(tmp_path):
    # "19,,24," is a row of numbers too: the X,Y row below it says which layout this is
    text = "19,,24,\nX,Y,X,Y\n0.1,4.0,0.1,3.0\n0.2,4.5,,\n"
    d = load(tmp_path, INTERFACE + 'format = "wpd"\ndataset = "24"\nunits = { b = "mm" }\n',
             {"b.csv": text})
    assert d.interface[0].b.tolist() == [0.003]


def test_one_dataset_in_an_all_datasets_export_needs_no_name(tmp_path):
    text = "Default Dataset,\nX,Y\n0.1,4.0\n0.2,4.5\n"
    d = load(tmp_path, INTERFACE + 'format = "wpd"\nunits = { b = "mm" }\n', {"b.csv": text})
    np.testing.assert_array_equal(d.interface[0].b, [0.004, 0.0045])


# ---- fix-ups ----------------------------------------------------------------------------------

def test_each_group_of_duplicates_is_averaged_and_reported(tmp_path):
    text = "t,b\n0.1,0.004\n0.2,0.005\n0.1,0.006\n0.2,0.007\n0.2,0.009\n0.3,0.01\n"
    d = load(tmp_path, INTERFACE, {"b.csv": text})
    np.testing.assert_allclose(d.interface[0].t, [0.1, 0.2, 0.3], rtol=0)
    # the mean of 2 or 3 floats: a few roundings, 1e-15 relative
    np.testing.assert_allclose(d.interface[0].b, [0.005, 0.007, 0.01], rtol=1e-15)
    averaged = [n for n in d.notes if "averaged" in n]
    assert len(averaged) == 2
    assert "2 points at t = 0.1 s (lines 2, 4): b averaged to 0.005 m" in averaged[0]
    assert "3 points at t = 0.2 s (lines 3, 5, 6): b averaged to 0.007 m" in averaged[1]


@pytest.mark.parametrize("entry, csv, line, fragment, value", [
    # b above h = 20 mm by 0.3 mm = 1.5% of h
    (INTERFACE + 'units = { b = "mm" }\n', "t,b\n0.1,4\n0.2,20.3\n", 3,
     "b = 20.3 mm is above 20 mm by 0.3 mm (1.50% of h = 20 mm): clipped to 20 mm", 0.02),
    # b below 0 by 0.3 mm, in m
    (INTERFACE, "t,b\n0.1,-0.0003\n0.2,0.004\n", 2,
     "b = -0.0003 m is below 0 m by 0.0003 m (1.50% of h = 0.02 m): clipped to 0 m", 0.0),
    # t before 0 by 10 ms, 1% of the last time 1 s
    (INTERFACE + 'units = { t = "ms" }\n', "t,b\n-10,0.005\n1000,0.004\n", 2,
     "t = -10 ms is before 0 ms by 10 ms (1.00% of the last time, 1000 ms): clipped to 0 ms",
     0.0),
    # Z above h by 1.95% of h: just inside the 2%
    (VELOCITY + 'units = { Z = "mm" }\n', "Z,U\n1,0\n20.39,0.3\n", 3,
     "Z = 20.39 mm is above 20 mm by 0.39 mm (1.95% of h = 20 mm): clipped to 20 mm", 0.02),
])
def test_an_overshoot_within_2_percent_is_clipped_and_says_by_how_much(tmp_path, entry, csv,
                                                                        line, fragment, value):
    name = "b.csv" if "interface" in entry else "u.csv"
    d = load(tmp_path, entry, {name: csv})
    o = (*d.interface, *d.velocity)[0]
    x, y = (o.t, o.b) if d.interface else (o.Z, o.U)
    assert value in (x[0], x[-1], y[0], y[-1])  # the edge itself, exactly
    assert f"{tmp_path / 'set' / name}:{line}: {fragment}" in d.notes


@pytest.mark.parametrize("entry, csv, message", [
    (INTERFACE + 'units = { b = "mm" }\n', "t,b\n0.1,4\n0.2,20.41\n",
     "b.csv:3: b = 20.41 mm is outside the valid range [0, 20] mm, above 20 mm by 0.41 mm: more "
     "than the 2% of h = 20 mm (0.4 mm) that is clipped"),
    (INTERFACE, "# digitised\nt,b\n0.1,-0.0005\n", "b.csv:3: b = -0.0005 m is outside the "
     "valid range [0, 0.02] m, below 0 m by 0.0005 m: more than the 2% of h = 0.02 m (0.0004 m) "
     "that is clipped"),
    (INTERFACE, "t,b\n-0.03,0.005\n1,0.004\n", "b.csv:2: t = -0.03 s is outside the valid "
     "range [0, 1000] s, before 0 s by 0.03 s: more than the 2% of the last time, 1 s (0.02 s) "
     "that is clipped"),
    (VELOCITY + 'units = { Z = "mm" }\n', "Z,U\n1,0\n25,0.3\n", "u.csv:3: Z = 25 mm is outside "
     "the valid range [0, 20] mm, above 20 mm by 5 mm: more than the 2% of h = 20 mm (0.4 mm) "
     "that is clipped"),
    (INTERFACE, "t,b\n1200,0.004\n", "b.csv:2: t = 1200 s is outside the valid range [0, 1000] "
     "s"),
    (VELOCITY + 'units = { U = "cm/s" }\n', "Z,U\n0.01,6000\n", "u.csv:2: U = 6000 cm/s is "
     "outside the valid range [-5000, 5000] cm/s"),
])
def test_beyond_2_percent_is_an_error_naming_line_value_and_range(tmp_path, entry, csv, message):
    name = "b.csv" if "interface" in entry else "u.csv"
    assert error(tmp_path, entry, {name: csv}) == f"{tmp_path / 'set'}/{message}"


# ---- dataset selection ------------------------------------------------------------------------

@pytest.mark.parametrize("dataset, fragment", [
    (None, "u.csv:1: 2 datasets in this export ('t = 0.16 s', 't = 0.39 s'); pick one with "
           'dataset = "NAME" in the manifest'),
    ("t = 0.93 s", "u.csv:1: dataset = 't = 0.93 s' is not in this export; its datasets: "
                   "'t = 0.16 s', 't = 0.39 s'; did you mean 't = 0.39 s'?"),
    ("late", "u.csv:1: dataset = 'late' is not in this export; its datasets: 't = 0.16 s', "
             "'t = 0.39 s'"),
])
def test_dataset_selection_errors_list_the_datasets(tmp_path, dataset, fragment):
    entry = VELOCITY + 'format = "wpd"\n' + (f'dataset = "{dataset}"\n' if dataset else "")
    assert error(tmp_path, entry, {"u.csv": ALL}).endswith(fragment)


@pytest.mark.parametrize("entry, csv, fragment", [
    (INTERFACE + 'format = "wpd"\ndataset = "A"\n', SINGLE,
     "b.csv:1: dataset = 'A' is given but this is a single-dataset WebPlotDigitizer export"),
    (INTERFACE + 'dataset = "A"\n', SINGLE, "manifest.toml:11: dataset = 'A' in [[interface]] "
     'picks a dataset of a WebPlotDigitizer export: it needs format = "wpd"'),
    (INTERFACE + 'format = "wdp"\n', SINGLE, "manifest.toml:11: format = 'wdp' in [[interface]] "
     "is not one of: csv, wpd"),
    (INTERFACE + 'format = "wpd"\n', "A,,B,\nX,Y,X\n", "b.csv:2: expected 'X,Y' for each "
     "dataset of a WebPlotDigitizer all-datasets export (an XY plot), found 'X,Y,X'"),
    (INTERFACE + 'format = "wpd"\n', "b, 22 deg,\nX,Y\n0.1,4\n", "b.csv:1: the row of dataset "
     "names does not line up with the 1 X,Y pairs of line 2"),
    (INTERFACE + 'format = "wpd"\n', "A,\nX,Y\n0.1,\n", "b.csv:3: dataset 'A' has t but no b "
     "on this row"),
])
def test_wpd_layout_errors(tmp_path, entry, csv, fragment):
    assert fragment in error(tmp_path, entry, {"b.csv": csv})


# ---- columns and units ------------------------------------------------------------------------

def test_columns_swap_reads_the_same_profile(tmp_path):
    zu = load(tmp_path / "a", VELOCITY, {"u.csv": "0.001,0.0\n0.01,0.2\n0.02,0.5\n"})
    uz = load(tmp_path / "b", VELOCITY + 'columns = ["U", "Z"]\n',
              {"u.csv": "0.0,0.001\n0.2,0.01\n0.5,0.02\n"})
    np.testing.assert_array_equal(uz.velocity[0].Z, zu.velocity[0].Z)
    np.testing.assert_array_equal(uz.velocity[0].U, zu.velocity[0].U)
    # a header in the other order says the same without the key
    header = load(tmp_path / "c", VELOCITY, {"u.csv": "U,Z\n0.0,0.001\n0.2,0.01\n0.5,0.02\n"})
    np.testing.assert_array_equal(header.velocity[0].U, zu.velocity[0].U)


@pytest.mark.parametrize("units, csv, t, b", [
    ('{ t = "ms", b = "mm" }', "t,b\n100,4.5\n250,5\n", [0.1, 0.25], [0.0045, 0.005]),
    ('{ b = "cm" }', "t,b\n0.1,0.45\n", [0.1], [0.0045]),
    ('{ t = "s", b = "m" }', "t,b\n0.1,0.0045\n", [0.1], [0.0045]),
])
def test_units_are_converted_to_si(tmp_path, units, csv, t, b):
    # converted on the decimal text, exactly: 0.45 cm is the double nearest 0.0045 m
    d = load(tmp_path, INTERFACE + f"units = {units}\n", {"b.csv": csv})
    np.testing.assert_array_equal(d.interface[0].t, t)
    np.testing.assert_array_equal(d.interface[0].b, b)
    assert any("converted" in n for n in d.notes) == ("ms" in units or "cm" in units)


@pytest.mark.parametrize("speed, k", [("m/s", 0), ("cm/s", 2), ("mm/s", 3)])
def test_speed_units(tmp_path, speed, k):
    d = load(tmp_path, VELOCITY + f'units = {{ U = "{speed}" }}\n', {"u.csv": "0.01,0.3\n"})
    assert d.velocity[0].U.tolist() == [float(f"0.3e-{k}")]


@pytest.mark.parametrize("edit, fragment", [
    ('units = { b = "s" }', "units.b = 's' in [[interface]] is not a length unit; valid: m, cm, "
                            "mm"),
    ('units = { t = "min" }', "units.t = 'min' in [[interface]] is not a time unit; valid: s, "
                              "ms"),
    ('units = { U = "cm/s" }', "units key 'U' in [[interface]] is not a column of interface "
                               "data; valid keys: t, b"),
    ('units = "mm"', "units = 'mm' in [[interface]] must be a table"),
    ('units = { b = ["mm"] }', "units.b = ['mm'] in [[interface]] is not a length unit"),
    ('columns = ["t", "Z"]', "columns = ['t', 'Z'] in [[interface]]: 'Z' is not a column of "
                             "interface data; valid names: t, b"),
    ('columns = ["b", "b"]', "columns = ['b', 'b'] in [[interface]] must name t and b once each"),
])
def test_bad_units_and_columns_name_key_value_and_choices(tmp_path, edit, fragment):
    message = error(tmp_path, INTERFACE + edit + "\n", {"b.csv": "0.1,0.004\n"})
    assert message == f"{tmp_path / 'set' / 'manifest.toml'}:11: {fragment}" or (
        message.startswith(f"{tmp_path / 'set' / 'manifest.toml'}:11: ") and fragment in message)


# ---- delimiters -------------------------------------------------------------------------------

@pytest.mark.parametrize("csv, note", [
    ("t;b\n0,1;0,004\n0,2;0,005\n", "columns separated by semicolons, decimal commas read as "
                                    "decimal points"),
    # WPD's "View Data" in a decimal-comma locale: "; " between columns, no header
    ("0,1; 0,004\n0,2; 0,005\n", "columns separated by semicolons, decimal commas read as "
                                  "decimal points"),
    ("t;b\n0.1;0.004\n0.2;0.005\n", "columns separated by semicolons"),
    ("t\tb\n0.1\t0.004\n0.2\t0.005\n", "columns separated by tabs"),
    ("t b\n0.1   0.004\n0.2 0.005\n", "columns separated by spaces"),
])
def test_semicolon_tab_and_space_delimiters(tmp_path, csv, note):
    d = load(tmp_path, INTERFACE, {"b.csv": csv})
    assert d.interface[0].t.tolist() == [0.1, 0.2]
    assert d.interface[0].b.tolist() == [0.004, 0.005]
    assert d.notes == (f"{tmp_path / 'set' / 'b.csv'}: {note}",)


# ---- the plain format as it was ---------------------------------------------------------------

def test_the_plain_format_loads_bit_for_bit_and_without_notes():
    # the shipped sets: '# comment', header 't,b' or 'Z,U', increasing, in SI
    for name in ("constant_nu", "mu_i"):
        d = load_dataset(ROOT / "data" / "synthetic" / name)
        assert d.notes == ()
        for o in (*d.interface, *d.velocity):
            raw = np.loadtxt(ROOT / "data" / "synthetic" / name / o.file, delimiter=",",
                             skiprows=2)
            x, y = (o.t, o.b) if hasattr(o, "t") else (o.Z, o.U)
            assert x.tobytes() == raw[:, 0].tobytes() and y.tobytes() == raw[:, 1].tobytes()


def test_a_plain_file_without_header_reads_as_with_it(tmp_path):
    with_header = load(tmp_path / "a", INTERFACE, {"b.csv": "t,b\n0.1,0.004\n0.2,0.005\n"})
    without = load(tmp_path / "b", INTERFACE, {"b.csv": "0.1,0.004\n0.2,0.005\n"})
    assert without.interface[0].t.tobytes() == with_header.interface[0].t.tobytes()
    assert without.interface[0].b.tobytes() == with_header.interface[0].b.tobytes()
    assert without.notes == with_header.notes == ()


# ---- the WPD twin, end to end -----------------------------------------------------------------

def test_the_wpd_twin_loads_with_every_fix_up_reported():
    d = load_dataset(TWIN)
    assert d.synthetic and "SYNTHETIC" in d.source
    manifest = (TWIN / "manifest.toml").read_text()
    assert manifest.startswith("# SYNTHETIC")
    kinds = {"converted": 5, "clipped": 2, "sorted": 2, "averaged": 1}
    for word, n in kinds.items():
        assert sum(word in note for note in d.notes) == n, (word, d.notes)
    assert len(d.notes) == sum(kinds.values())
    assert all(pathlib.Path(n.split(":")[0].split(" (dataset")[0]).is_file() for n in d.notes)


def test_jaxflow_calibrate_prints_each_fix_up_as_a_warning(capsys):
    # the warnings come as soon as the campaign is loaded: a run refused right after (its --json
    # would overwrite a data file) shows them without fitting anything
    data_file = TWIN / "velocity_22deg.csv"
    code = main(["calibrate", str(ROOT / "calibration" / "wpd_twin.toml"), "--json",
                 str(data_file)])
    err = capsys.readouterr().err.splitlines()
    notes = load_dataset(TWIN).notes
    assert code == 2 and len(notes) == 10
    assert err[:-1] == [f"jaxflow: warning: {note}" for note in notes]
    assert err[-1].startswith("jaxflow calibrate: error: --json") and "data set file" in err[-1]


def test_the_wpd_twin_calibration_recovers_nu_and_delta():
    # The committed campaign (preset default: nz = 200), through the Python API: the command
    # line adds only the warnings (above) and the plot.
    # Tolerance: 3 standard errors of the fit, each. The data are committed, so the test is
    # deterministic; they give nu +1.9 sigma, delta +0.0 sigma. Fitting the same clicks
    # without noise gives nu +0.6 sigma, delta -0.8 sigma: the projection scheme at nz = 200
    # against the moving-interface data at nY = 400, a bias under one error bar. Regenerated
    # with seeds 1-6, the data gave |z| <= 2.3 (nu +0.4 ... +2.1, delta -2.3 ... +0.6;
    # data/README.md), so 3 sigma holds the regenerated twin too, while a wrong unit (a factor
    # 10 or more in b, U or Z) or a curve mis-sorted or mis-averaged moves nu or delta far more:
    # the window is +-2% of nu and +-0.012 deg of delta (sigma 0.67% and 0.004 deg), and sigma
    # is bounded so that a wider error bar cannot make the test pass unnoticed.
    record = calibrate(load_campaign(ROOT / "calibration" / "wpd_twin.toml"),
                       log=lambda message: None)
    truth = {"nu": 3e-5, "delta_deg": 26.5}  # make_wpd_twin.py
    assert record["converged"]
    for name, value in truth.items():
        fitted, sigma = record["parameters"][name], record["uncertainty"][name]
        assert sigma < (0.01 * value if name == "nu" else 0.01)  # 1% of nu, 0.01 deg
        assert abs(fitted - value) <= 3.0 * sigma, (name, fitted, sigma)
        start = record["initial"]["parameters"][name]
        assert abs(start - value) > 30.0 * sigma  # it started far away: the fit moved it
