"""`jaxflow simulate --source-file`: a measured S(t) read as a digitised curve
(jaxflow.calibrate.curves): delimiters detected, header t,S optional, rows sorted, rows at one
time averaged, each fix-up one warning line; bad input one error line naming file, line, value."""

import json

import pytest

from jaxflow.cli import main

# A short, coarse run: these tests are about reading the file, not about the flow.
RUN = ["simulate", "--nz", "20", "--t-end", "0.05"]


def run(argv):
    try:
        return main(argv)
    except SystemExit as exit_:  # argparse's own errors
        return exit_.code


def simulate_with(tmp_path, text, name="S.csv"):
    source, out = tmp_path / name, tmp_path / "r.json"
    source.write_text(text)
    code = run([*RUN, "--quiet", "--source-file", str(source), "--json", str(out)])
    return code, (json.loads(out.read_text()) if out.exists() else None), source


@pytest.mark.parametrize("text", [
    "t,S\n0,0.2\n1,0.8\n",          # the documented form
    "S,t\n0.2,0\n0.8,1\n",          # columns named in another order
    "0,0.2\n1,0.8\n",               # no header
    "t;S\n0;0,2\n1;0,8\n",          # semicolons and decimal commas
    "0\t0.2\n1\t0.8\n",             # tabs
    "# measured upstream\n0 0.2\n\n1 0.8\n",  # spaces, a comment, a blank line
])
def test_the_same_series_in_every_layout(tmp_path, text):
    code, record, _ = simulate_with(tmp_path, text)
    assert code == 0
    source = record["source"]
    assert source["kind"] == "tabulated" and source["quantity"] == "S"
    # decimal text to double is one rounding whichever the layout: equal exactly
    assert source["times"] == [0.0, 1.0] and source["values"] == [0.2, 0.8]


def test_unsorted_and_doubled_rows_are_fixed_with_a_warning_each(tmp_path, capsys):
    code, record, source = simulate_with(tmp_path, "t,S\n0.5,0.2\n0,0.3\n0.5,0.4\n2,0.35\n")
    assert code == 0
    assert record["source"]["times"] == [0.0, 0.5, 2.0]
    # (0.2 + 0.4) / 2 in doubles: one addition and one halving, within an ulp of 0.3
    assert record["source"]["values"] == pytest.approx([0.3, 0.3, 0.35], rel=1e-15, abs=0)
    warnings = [line for line in capsys.readouterr().err.splitlines()
                if line.startswith("jaxflow: warning:")]
    assert len(warnings) == 2, warnings
    assert "points sorted by increasing t" in warnings[0] and str(source) in warnings[0]
    assert ("2 points at t = 0.5 s (lines 2, 4): S averaged to 0.3 m/s^2" in warnings[1])


@pytest.mark.parametrize("text, where, fragment", [
    ("t,S\n0,0.2\n1,abc\n", 3, "S = 'abc' is not a number"),
    ("t,S\n0,0.2\n1,5000\n", 3, "S = 5000 m/s^2 is outside the valid range [-1000, 1000] m/s^2"),
    ("t,S\n0,0.2\n1,nan\n", 3, "S = nan is not finite"),
    ("t,S\n-1,0.2\n1,0.8\n", 2, "t = -1 s is outside the valid range [0, 1000] s"),
    ("time,S\n0,0.2\n", 1, "header must be 't,S', found 'time,S'"),
    ("t,S\n0,0.2,7\n", 2, "expected 2 values, found 3"),
])
def test_bad_rows_are_one_line_naming_file_line_and_value(tmp_path, capsys, text, where,
                                                          fragment):
    code, record, source = simulate_with(tmp_path, text)
    assert code == 2 and record is None
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert f"{source}:{where}: {fragment}" in err[0], err[0]


def test_an_empty_file_is_refused(tmp_path, capsys):
    code, record, source = simulate_with(tmp_path, "# nothing measured\n")
    assert code == 2 and record is None
    err = capsys.readouterr().err.strip()
    assert f"{source}: empty file" in err
