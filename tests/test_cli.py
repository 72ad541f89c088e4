"""The command line contract of `jaxflow simulate` (issue 2, point 6)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from jaxflow.cli import main

KEYS = {"scheme", "scene", "t", "b", "t_stop", "t_c", "b_min", "profiles", "wall_time_s"}


def test_default_run_writes_json_and_plot(tmp_path):
    out, png = tmp_path / "run.json", tmp_path / "run.png"
    assert main(["simulate", "--nz", "50", "--json", str(out), "--plot", str(png), "--quiet"]) == 0
    record = json.loads(out.read_text())
    assert KEYS <= set(record)
    assert record["scheme"] == "projection"
    assert record["scene"]["theta_deg"] == pytest.approx(22.0)
    assert record["scene"]["rheology"] == {"kind": "constant", "nu": 5e-5}
    assert len(record["t"]) == len(record["b"]) and record["t"][0] == 0.0
    assert isinstance(record["t_stop"], float) and 0.5 < record["t_stop"] < 1.4
    assert all(set(p) == {"t", "b", "Z", "U"} and len(p["Z"]) == 50 for p in record["profiles"])
    # b at each profile's time is b(t) interpolated (b recorded every step by default; round-off)
    for p in record["profiles"]:
        assert p["b"] == pytest.approx(np.interp(p["t"], record["t"], record["b"]), abs=1e-15)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".jaxflow-")]


def test_inviscid_auto_runs_the_exact_solution_and_snapshots_are_honoured(tmp_path):
    out = tmp_path / "inviscid.json"
    assert main(["simulate", "--rheology", "inviscid", "--theta", "19", "--snapshots", "0,0.25,0.5",
                 "--json", str(out), "--quiet"]) == 0
    record = json.loads(out.read_text())
    assert record["scheme"] == "analytic"
    assert [p["t"] for p in record["profiles"]] == [0.0, 0.25, 0.5]
    assert record["t_stop"] == pytest.approx(0.789, abs=1e-3)  # Table 1: 0.79 s


def test_mu_i_run_records_its_rheology(tmp_path):
    out = tmp_path / "mui.json"
    assert main(["simulate", "--rheology", "mu-i", "--mu2-deg", "29", "--nz", "40",
                 "--json", str(out), "--quiet"]) == 0
    record = json.loads(out.read_text())
    assert record["scheme"] == "projection" and "mu(I)" in record["reason"]
    assert record["scene"]["rheology"]["kind"] == "mu-i"
    assert record["scene"]["rheology"]["mu2_deg"] == pytest.approx(29.0)


def test_a_run_that_does_not_stop_reports_null(tmp_path):
    out = tmp_path / "short.json"
    assert main(["simulate", "--nz", "20", "--t-end", "0.1", "--json", str(out), "--quiet"]) == 0
    assert json.loads(out.read_text())["t_stop"] is None


@pytest.mark.parametrize("args, fragment", [
    (["--nu", "-1e-5"], "nu = -1e-05 is out of range; valid range [0, inf) m^2/s"),
    (["--h", "0"], "h = 0 is out of range; valid range [1e-09, 1000] m"),
    (["--b0", "0.02"], "b0 = 0.02 is out of range; valid range [0, 0.02) m"),
    (["--nz", "3"], "nz = 3 is out of range"),
    (["--theta", "nan"], "theta = nan is not finite"),
    (["--theta", "abc"], "argument --theta: invalid float value: 'abc'"),
    (["--profile", "parabolic"], "argument --profile: invalid choice: 'parabolic'"),
    (["--rheology", "mu-i", "--mu2-deg", "25"],
     "mu2-deg = 25 is out of range; valid range (26, 56.3)"),
    (["--scheme", "moving-interface", "--dt-max", "0"], "dt_max = 0 is out of range"),
    (["--scheme", "moving-interface", "--rheology", "inviscid"],
     "scheme = 'moving-interface' needs nu > 0"),
    (["--scheme", "analytic"], "scheme = 'analytic' needs an inviscid scene"),
    (["--snapshots", "0,x"], "--snapshots = '0,x' must be comma-separated times"),
    (["--snapshots", "5"], "snapshot time = 5 is out of range"),
    (["--t-end", "-1"], "t_end = -1 is out of range"),
])
def test_bad_input_exits_2_with_one_line_and_no_file(tmp_path, capsys, args, fragment):
    out, png = tmp_path / "bad.json", tmp_path / "bad.png"
    assert run(["simulate", *args, "--json", str(out), "--plot", str(png)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and fragment in err[0], err
    assert not os.listdir(tmp_path)


def run(argv):
    """main() as the shell sees it: argparse's own errors arrive as SystemExit."""
    try:
        return main(argv)
    except SystemExit as exit_:
        return exit_.code


def test_console_script_exit_code_and_single_line(tmp_path):
    # The installed entry point, as a user runs it: exit status 2, one line, no traceback.
    proc = subprocess.run([sys.executable, "-m", "jaxflow.cli", "simulate", "--h", "-1"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip() == ("jaxflow simulate: error: h = -1 is out of range; "
                                   "valid range [1e-09, 1000] m")


def test_figures_command_writes_pngs_and_json_atomically(tmp_path, monkeypatch):
    # The full set takes ~30 s and runs in the notebook test; here one cheap figure checks the
    # command's contract: PNG + figures.json in --out, nothing left in the staging folder.
    from jaxflow import figures

    monkeypatch.setattr(figures, "ALL", {"table1": lambda out: figures.table_1(out, nz=20)})
    out = tmp_path / "figs"
    assert main(["figures", "--out", str(out), "--quiet"]) == 0
    assert sorted(os.listdir(out)) == ["figures.json", "table1.png"]
    record = json.loads((out / "figures.json").read_text())
    rows = record["table1"]["rows"]
    assert [r["experiment"] for r in rows] == [0.94, 1.3, 3.3]  # Table 1, experiments row
    assert record["table1"]["png"] == str(out / "table1.png")
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".jaxflow")]


def test_unwritable_output_is_one_line_and_leaves_nothing(tmp_path, capsys):
    folder = tmp_path / "out"
    folder.mkdir()
    assert run(["simulate", "--nz", "20", "--json", str(folder)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is a folder" in err[0]
    assert os.listdir(folder) == [] and sorted(os.listdir(tmp_path)) == ["out"]
