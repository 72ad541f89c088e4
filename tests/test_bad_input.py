"""Bad data sets and campaigns (issue 7): each gives one line naming the file and the line.

tests/test_calibration.py already covers a wrong header, NaN, a value out of range, a short row,
an empty CSV, a missing CSV, a typo in [[interface]] and [campaign], a
parameter free and fixed, an initial value outside its bounds, a delta bound below the steepest
slope and a parameter of the wrong rheology. The cases here are the others, and they also check
the line number.
"""

import pathlib

import pytest

from jaxflow.calibrate import load_campaign, load_dataset

ROOT = pathlib.Path(__file__).resolve().parents[1]
CONSTANT_NU = ROOT / "data" / "synthetic" / "constant_nu"  # slopes 19, 22, 24 deg
MU_I = ROOT / "data" / "synthetic" / "mu_i"  # slopes 19, 22, 24 deg

MANIFEST = """[dataset]
name = "t"
source = "test"
synthetic = true

[scene]
h = 0.02
b0 = 0.005

[[interface]]
theta_deg = 22.0
file = "b.csv"
sigma = 1e-4

[[velocity]]
theta_deg = 22.0
time = 0.5
file = "u.csv"
sigma = 0.01

[[stopping_time]]
theta_deg = 22.0
value = 1.3
sigma = 0.1
"""
HUGE = "1" + "0" * 400  # an integer beyond the float range (1.8e308)
B_CSV = "t,b\n0.1,0.004\n0.2,0.005\n"
U_CSV = "Z,U\n0.006,0.01\n0.01,0.2\n"


def line_of(text, needle, after=None):
    """1-based number of the first line of ``text`` containing ``needle`` (after ``after``)."""
    lines = text.split("\n")
    start = line_of(text, after) if after else 0
    return next(i for i, line in enumerate(lines[start:], start=start + 1) if needle in line)


def write_set(folder, manifest=MANIFEST, files=None):
    folder.mkdir(parents=True, exist_ok=True)
    raw = manifest if isinstance(manifest, bytes) else manifest.encode()
    (folder / "manifest.toml").write_bytes(raw)
    for name, text in {"b.csv": B_CSV, "u.csv": U_CSV, **(files or {})}.items():
        (folder / name).write_bytes(text if isinstance(text, bytes) else text.encode())
    return folder


def error_of(load, target):
    """The message of the ValueError that ``load(target)`` raises, checked to be one line."""
    with pytest.raises(ValueError) as info:
        load(target)
    message = str(info.value)
    assert len(message.splitlines()) == 1, message
    assert type(info.value) is ValueError  # not a UnicodeDecodeError, TOMLDecodeError, ...
    return message


def test_the_valid_set_loads(tmp_path):
    # the baseline every case below edits: one change makes it fail, nothing else
    data = load_dataset(write_set(tmp_path / "set"))
    assert data.n_observations == 5


# ---- files ------------------------------------------------------------------------------------

def test_missing_folder_and_missing_manifest(tmp_path):
    message = error_of(load_dataset, tmp_path / "nowhere")
    assert message == f"{tmp_path / 'nowhere'}: data set folder not found"
    (tmp_path / "empty").mkdir()
    message = error_of(load_dataset, tmp_path / "empty")
    assert message == f"{tmp_path / 'empty' / 'manifest.toml'}: file not found"


def test_malformed_manifest_names_the_line(tmp_path):
    text = MANIFEST.replace("sigma = 1e-4", "sigma = ")
    message = error_of(load_dataset, write_set(tmp_path / "set", text))
    line = line_of(text, "sigma = ")
    assert message.startswith(f"{tmp_path / 'set' / 'manifest.toml'}:{line}: not valid TOML")


@pytest.mark.parametrize("target", ["manifest.toml", "b.csv"])
def test_text_that_is_not_utf8_names_the_file_and_line(tmp_path, target):
    folder = write_set(tmp_path / "set")
    raw = (folder / target).read_bytes()
    (folder / target).write_bytes(raw.replace(b"0.1", b"0.1\xff", 1))  # a Latin-1 byte
    message = error_of(load_dataset, folder)
    line = line_of(raw.decode(), "0.1")
    assert message.startswith(f"{folder / target}:{line}: not UTF-8 text (byte 0xff")


def test_missing_csv_is_reported_at_its_manifest_line(tmp_path):
    text = MANIFEST.replace('file = "u.csv"', 'file = "missing.csv"')
    message = error_of(load_dataset, write_set(tmp_path / "set", text))
    line = line_of(text, "missing.csv")
    assert message == (f"{tmp_path / 'set' / 'manifest.toml'}:{line}: file = 'missing.csv': "
                       f"{tmp_path / 'set' / 'missing.csv'}: file not found")


def test_a_spreadsheet_byte_order_mark_is_accepted(tmp_path):
    # Excel's "CSV UTF-8" starts with a BOM; it used to be read as part of the header name
    folder = write_set(tmp_path / "set", files={"b.csv": "\ufeff" + B_CSV})
    assert load_dataset(folder).interface[0].t.tolist() == [0.1, 0.2]


# ---- CSV contents -----------------------------------------------------------------------------

@pytest.mark.parametrize("name, csv, line, fragment", [
    ("b.csv", "time,b\n0.1,0.004\n", 1, "header must be 't,b', found 'time,b'"),
    ("u.csv", "t,b\n0.006,0.01\n", 1, "header must be 'Z,U', found 't,b'"),
    # unsorted and repeated times are fixed up now (tests/test_wpd.py); an early time is not
    ("b.csv", "# digitised\nt,b\n-0.1,0.004\n0.1,0.005\n", 3, "t = -0.1 s is outside the "
                                                              "valid range [0, 1000] s"),
    ("u.csv", "Z,U\n0.01,0.1\n0.006,0.2\n0.004;0.1\n", 4, "expected 2 values, found 1"),
    ("u.csv", "Z,U\n0.006,fast\n", 2, "U = 'fast' is not a number"),
    ("u.csv", "Z,U\n0.006,inf\n", 2, "U = inf is not finite; valid range [-50, 50]"),
    ("u.csv", "Z,U\n0.006,0.01\n5,0.02\n", 3, "Z = 5 m is outside the valid range [0, 0.02] m"),
    ("b.csv", "t,b\r\n0.1,0.004\r\n\r\n0.3,1.0\r\n", 4, "b = 1 m is outside the valid range "
                                                         "[0, 0.02] m"),
])
def test_csv_errors_name_the_file_line_and_value(tmp_path, name, csv, line, fragment):
    folder = write_set(tmp_path / "set", files={name: csv})
    message = error_of(load_dataset, folder)
    assert message.startswith(f"{folder / name}:{line}: ") and fragment in message, message


# ---- manifest contents ------------------------------------------------------------------------

@pytest.mark.parametrize("edit, needle, fragment", [
    (("synthetic = true", "synthetic = true\nsynthetc = 1"), "synthetc",
     "unknown key 'synthetc' in [dataset]; did you mean 'synthetic'?"),
    (("b0 = 0.005", "b0 = 0.005\nalpah1 = 70.0"), "alpah1 =",
     "unknown key 'alpah1' in [scene]; did you mean 'alpha1'?"),
    (("time = 0.5", "time = 0.5\ntimes = 0.6"), "times",
     "unknown key 'times' in [[velocity]]; did you mean 'time'?"),
    (("value = 1.3", "value = 1.3\nvalu = 1.3"), "valu =",
     "unknown key 'valu' in [[stopping_time]]; did you mean 'value'?"),
    (("[[stopping_time]]", "[[stopping_times]]"), "stopping_times",
     "unknown key 'stopping_times' in manifest.toml; did you mean 'stopping_time'?"),
])
def test_unknown_manifest_keys_suggest_the_right_one(tmp_path, edit, needle, fragment):
    text = MANIFEST.replace(*edit)
    message = error_of(load_dataset, write_set(tmp_path / "set", text))
    assert message == f"{tmp_path / 'set' / 'manifest.toml'}:{line_of(text, needle)}: {fragment}"


def test_a_key_with_a_newline_stays_on_one_line(tmp_path):
    text = MANIFEST.replace("h = 0.02", 'h = 0.02\n"h\\nb0" = 1')  # a quoted TOML key
    message = error_of(load_dataset, write_set(tmp_path / "set", text))
    assert "unknown key 'h\\nb0' in [scene]" in message


@pytest.mark.parametrize("edit, needle, fragment", [
    (("b0 = 0.005", "b0 = 0.02"), "b0 =", "b0 = 0.02 in [scene] is out of range; valid range "
                                          "[0, 0.02)"),
    (("b0 = 0.005", "b0 = 0.005\nphi = 1.5"), "phi", "phi = 1.5 in [scene] is out of range; "
                                                     "valid range (0, 1]"),
    (("theta_deg = 22.0\nfile = \"b.csv\"", "theta_deg = 90.0\nfile = \"b.csv\""), "90.0",
     "theta_deg = 90 in [[interface]] is out of range; valid range (0, 90)"),
    (("h = 0.02", f"h = {HUGE}"), "h = ", "in [scene] is out of range; valid range (0, 10]"),
    (("[scene]\nh = 0.02\nb0 = 0.005", "[scene]\nh = 0.004"), "h = ",
     "h = 0.004 m in [scene] leaves no room for the initial static layer b0 = 0.005 m (default)"),
    (("b0 = 0.005", 'b0 = 0.005\ninitial_profile = "parabolic"'), "initial_profile",
     "initial_profile = 'parabolic' is not one of linear, exponential, bagnold"),
])
def test_manifest_values_name_parameter_value_and_range(tmp_path, edit, needle, fragment):
    text = MANIFEST.replace(*edit)
    message = error_of(load_dataset, write_set(tmp_path / "set", text))
    assert message.startswith(f"{tmp_path / 'set' / 'manifest.toml'}:{line_of(text, needle)}: ")
    assert fragment in message, message


@pytest.mark.parametrize("edits, needle, fragment", [
    ([("h = 0.02", 'h = "0.02"')], "h = ", "h = '0.02' in [scene] must be a number"),
    ([("[dataset]", "fact = [1, 2]\n[dataset]")], "fact =",
     "'fact' entry 1 must be a table [[fact]], found 1"),
    ([("[dataset]", "fact = 3\n[dataset]")], "fact =",
     "'fact' must be an array of tables [[fact]]"),
    ([("[scene]\nh = 0.02\nb0 = 0.005\n", ""), ("[dataset]", "scene = 3\n[dataset]")], "scene =",
     "'scene' in manifest.toml must be a table [scene], found 3"),
    ([('name = "t"', "name = 7")], "name =", "[dataset] needs a non-empty 'name' string"),
])
def test_wrong_types_are_one_line_errors(tmp_path, edits, needle, fragment):
    # these raised TypeError ('int' object is not iterable) or pointed at the [dataset] header
    text = MANIFEST
    for edit in edits:
        text = text.replace(*edit)
    message = error_of(load_dataset, write_set(tmp_path / "set", text))
    assert message == f"{tmp_path / 'set' / 'manifest.toml'}:{line_of(text, needle)}: {fragment}"


def test_errors_in_a_later_table_point_into_that_table(tmp_path):
    # a second [[interface]] whose header carries a comment: its sigma is reported at its own
    # line, not at the first table's sigma (headers were matched only without comments)
    text = MANIFEST.replace("[[velocity]]", '[[interface]]  # second slope\ntheta_deg = 24.0\n'
                            'file = "b.csv"\nsigma = -1.0\n\n[[velocity]]')
    message = error_of(load_dataset, write_set(tmp_path / "set", text))
    line = line_of(text, "sigma = -1.0")
    assert message.startswith(f"{tmp_path / 'set' / 'manifest.toml'}:{line}: sigma = -1 in "
                              "[[interface]] is out of range; valid range (0, 0.02]")


# ---- campaigns --------------------------------------------------------------------------------

CAMPAIGN = """[campaign]
dataset = "{dataset}"
rheology = "constant"
nz = 20

[parameters]
nu = {{ initial = 3e-5, bounds = [1e-5, 1e-4] }}
delta_deg = {{ initial = 26.5, bounds = [25.5, 28.0] }}

[optimizer]
steps = 4
"""


def campaign(tmp_path, edit=("", ""), dataset=CONSTANT_NU):
    text = CAMPAIGN.format(dataset=dataset).replace(*edit)
    path = tmp_path / "c.toml"
    path.write_text(text)
    return path, text


def campaign_error(tmp_path, edit, needle, dataset=CONSTANT_NU, after=None):
    """(message, expected "file:line: " prefix) of a campaign edited by ``edit``."""
    path, text = campaign(tmp_path, edit, dataset)
    return error_of(load_campaign, path), f"{path}:{line_of(text, needle, after)}: "


def test_the_valid_campaign_loads(tmp_path):
    assert load_campaign(campaign(tmp_path)[0]).names == ("nu", "delta_deg")


def test_missing_and_malformed_campaign_files(tmp_path):
    assert error_of(load_campaign, tmp_path / "none.toml") == f"{tmp_path / 'none.toml'}: file " \
                                                              "not found"
    assert error_of(load_campaign, tmp_path) == f"{tmp_path}: file not found"  # a folder
    message, where = campaign_error(tmp_path, ("steps = 4", "steps = 4 4"), "steps")
    assert message.startswith(where + "not valid TOML")


def test_a_missing_data_set_is_reported_at_the_dataset_line(tmp_path):
    message, where = campaign_error(tmp_path, ("", ""), "dataset =", dataset=tmp_path / "nope")
    assert message == (f"{where}data set '{tmp_path / 'nope'}': {tmp_path / 'nope'}: data set "
                       "folder not found")


def test_a_data_set_path_through_a_symlink_loop(tmp_path):
    # Path.resolve() raised RuntimeError ("Symlink loop") before the data set was even looked for
    (tmp_path / "loop").symlink_to(tmp_path / "loop")
    message, where = campaign_error(tmp_path, ("", ""), "dataset =", dataset="loop/set")
    assert message == (f"{where}data set 'loop/set': {tmp_path / 'loop' / 'set'}: data set "
                       "folder not found")


@pytest.mark.parametrize("edit, needle, fragment", [
    (("[optimizer]", "[fixed]\nalpah1 = 50.0\n[optimizer]"), "alpah1 =",
     "unknown key 'alpah1' in [fixed]; did you mean 'alpha1'?"),
    (("steps = 4", "step = 4"), "step =", "unknown key 'step' in [optimizer]; did you mean "
                                          "'steps'?"),
    (("initial = 26.5", "initail = 26.5"), "initail", "unknown key 'initail' in parameter "
                                                      "delta_deg; did you mean 'initial'?"),
    (("[optimizer]", "[optimiser]"), "[optimiser]", "unknown key 'optimiser' in the campaign "
                                                    "file; did you mean 'optimizer'?"),
])
def test_unknown_campaign_keys_suggest_the_right_one(tmp_path, edit, needle, fragment):
    message, where = campaign_error(tmp_path, edit, needle)
    assert message == where + fragment


def test_free_and_fixed_is_reported_at_the_fixed_line(tmp_path):
    message, where = campaign_error(tmp_path, ("[optimizer]", "[fixed]\nnu = 1e-5\n[optimizer]"),
                                    "nu =", after="[fixed]")
    assert message == where + "nu is both free ([parameters]) and fixed ([fixed])"


@pytest.mark.parametrize("edit, needle, fragment", [
    (("initial = 26.5", "initial = 25.5"), "delta_deg =",  # on a bound: not strictly inside
     "delta_deg: initial = 25.5 deg is not strictly inside its bounds [25.5, 28]"),
    (("initial = 3e-5", "initial = 1e-6"), "nu =",
     "nu: initial = 1e-06 m^2/s is not strictly inside its bounds [1e-05, 0.0001]"),
    (("[25.5, 28.0]", "[28.0, 25.5]"), "delta_deg =",
     "delta_deg: bounds [28, 25.5] must have low < high"),
    (("[1e-5, 1e-4]", "[1e-5, true]"), "nu =",
     "nu: bounds = [1e-05, True] must be [low, high], two finite numbers"),
    (("[25.5, 28.0]", "[24.0, 28.0]"), "delta_deg =",  # at the steepest slope, 24 deg
     "delta_deg: lower bound 24 deg is at or below the data set's steepest slope 24 deg; a "
     "static layer needs delta > theta (eq. 11): valid range (24, 90) deg"),
])
def test_bounds_name_parameter_value_and_range(tmp_path, edit, needle, fragment):
    message, where = campaign_error(tmp_path, edit, needle)
    assert message == where + fragment


def test_a_bound_beyond_the_float_range(tmp_path):
    # TOML integers are unbounded in tomllib; float() of this one raised OverflowError
    message, where = campaign_error(tmp_path, ("[1e-5, 1e-4]", f"[1e-5, {HUGE}]"), "nu =")
    assert message.startswith(where + "nu: bounds = [1e-05, 1000")
    assert message.endswith("... must be [low, high], two finite numbers")
    assert len(message) < 200  # the 400 digits are cut


def test_a_fixed_delta_at_or_below_the_steepest_slope(tmp_path):
    # mu(I) with delta fixed at the steepest slope of the data set (24 deg): no static layer
    path, text = campaign(tmp_path, ('rheology = "constant"', 'rheology = "mu-i"'), MU_I)
    text = (text.replace("nu = { initial = 3e-5, bounds = [1e-5, 1e-4] }",
                         "mu2_deg = { initial = 31.0, bounds = [30.0, 40.0] }")
            .replace("delta_deg = { initial = 26.5, bounds = [25.5, 28.0] }\n", "")
            .replace("[optimizer]", "[fixed]\ndelta_deg = 24.0\n[optimizer]"))
    path.write_text(text)
    message = error_of(load_campaign, path)
    assert message == (f"{path}:{line_of(text, 'delta_deg = 24.0')}: delta_deg = 24 deg is at or "
                       "below the data set's steepest slope 24 deg (eq. 11): valid range (24, 90) "
                       "deg")


@pytest.mark.parametrize("edit, needle, fragment", [
    (("[optimizer]", '[fixed]\ninitial_profile = "parabolic"\n[optimizer]'), "initial_profile",
     "initial_profile = 'parabolic' is not one of linear, exponential, bagnold"),
    (("[optimizer]", '[fixed]\nalpha1 = "70"\n[optimizer]'), "alpha1",
     "alpha1 = '70' in [fixed] must be a number"),
    (("[optimizer]", "[fixed]\nh = 0.004\n[optimizer]"), "h = 0.004",
     "h = 0.004 m in [fixed] leaves no room for the initial static layer b0 = 0.005 m (the data "
     "set); valid range (0.005, 10] m, or set b0"),
    (('rheology = "constant"', 'rheology = ["constant"]'), "rheology",  # was TypeError
     "rheology = ['constant'] is not one of: constant, mu-i"),
    (("nz = 20", "nz = 2.5"), "nz =", "nz = 2.5 must be an integer in [4, 100000]"),
    (("steps = 4", "steps = -1"), "steps =", "steps = -1 must be an integer in [0, 100000]"),
    (("[campaign]", "fixed = 1\n[campaign]"), "fixed =",
     "'fixed' in the campaign file must be a table [fixed], found 1"),
])
def test_campaign_values_and_types(tmp_path, edit, needle, fragment):
    # [fixed] was not checked at all: a string there failed deep inside the fit
    message, where = campaign_error(tmp_path, edit, needle)
    assert message == where + fragment


def test_a_parameter_as_a_dotted_table_loads(tmp_path):
    # [parameters.nu] is valid TOML for the same table; its line lookup raised TypeError
    path, text = campaign(tmp_path, ("nu = {{ initial = 3e-5, bounds = [1e-5, 1e-4] }}", ""))
    text = text.replace("nu = { initial = 3e-5, bounds = [1e-5, 1e-4] }\n", "")
    path.write_text(text + "\n[parameters.nu]\ninitial = 3e-5\nbounds = [1e-5, 1e-4]\n")
    assert load_campaign(path).free[1].initial == 3e-5


def test_campaign_presets_and_stepping(tmp_path):
    # A preset sets nz, courant and stepping; explicit keys override it; implicit steps are
    # refused for mu(I), and an explicit courant above 1 is refused (CFL condition, eq. 30).
    from jaxflow.timegrid import PRESETS
    base = (pathlib.Path(__file__).parents[1] / "calibration" / "quickstart.toml").read_text()
    data = pathlib.Path(__file__).parents[1] / "data" / "synthetic" / "constant_nu"

    def load(extra, remove_nz=True):
        text = base.replace('dataset = "../data/synthetic/constant_nu"', f'dataset = "{data}"')
        if remove_nz:
            text = text.replace("nz = 40\n", "")
        text = text.replace("[campaign]\n", "[campaign]\n" + extra)
        path = tmp_path / "c.toml"
        path.write_text(text)
        return load_campaign(path)

    fast = load('preset = "fast"\n')
    assert (fast.nz, fast.courant, fast.stepping) == tuple(
        PRESETS["fast"][k] for k in ("nz", "courant", "stepping"))
    assert load('preset = "fine"\n', remove_nz=False).nz == 40
    assert load('stepping = "implicit"\ncourant = 20.0\n').courant == 20.0
    with pytest.raises(ValueError, match=r"c\.toml:\d+: .*preset = 'fastest' is not one of"):
        load('preset = "fastest"\n')
    with pytest.raises(ValueError, match="courant"):
        load("courant = 2.0\n")
