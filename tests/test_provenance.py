"""Every JSON the command line writes says how it was made; compiled programs are kept between
runs (issue 14, items 2 and 3)."""

import hashlib
import json
import os
import subprocess
import sys

import pytest

from jaxflow import __version__, cli
from jaxflow._provenance import shown
from jaxflow.cli import main

KEYS = {"version", "command", "jax_version", "devices", "inputs", "timestamp"}


def check(record, inputs=()):
    p = record["provenance"]
    assert set(p) == KEYS
    assert p["version"] == __version__ and p["devices"] and p["command"]
    for path in inputs:  # shown relative to the working folder when inside it
        assert p["inputs"][shown(path)] == hashlib.sha256(path.read_bytes()).hexdigest()


def test_simulate_records_its_provenance(tmp_path):
    source = tmp_path / "S.csv"
    source.write_text("t,S\n0,0.2\n1,0.8\n")
    out = tmp_path / "r.json"
    assert main(["simulate", "--nz", "20", "--quiet", "--source-file", str(source),
                 "--json", str(out)]) == 0
    record = json.loads(out.read_text())
    check(record, [source])
    assert record["source"]["kind"] == "tabulated"


def test_calibrate_records_its_provenance():
    import dataclasses
    import pathlib

    from jaxflow.calibrate import calibrate, load_campaign

    campaign = load_campaign("calibration/quickstart.toml")
    record = calibrate(dataclasses.replace(campaign, steps=0), log=lambda msg: None)
    check(record, [pathlib.Path(campaign.path), *map(pathlib.Path, campaign.dataset.files)])


def test_version_option():
    run = subprocess.run([sys.executable, "-m", "jaxflow.cli", "--version"], capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0 and run.stdout.strip() == f"jaxflow {__version__}"


def cache_env(tmp_path, setting):
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["JAXFLOW_CACHE_DIR"] = str(tmp_path / "cache") if setting == "folder" else "off"
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    return env


@pytest.mark.parametrize("setting", ["folder", "off"])
def test_compiled_programs_are_kept_between_runs(tmp_path, setting):
    # The command line keeps JAX's compiled programs in JAXFLOW_CACHE_DIR (or the user's cache
    # folder), moved there from the process's own folder (.run-<pid>) when it ends; "off" keeps
    # none. (That a second run is faster is measured, not asserted: docs/warm_start.md.)
    cache = tmp_path / "cache"
    kept = []
    for _ in range(2 if setting == "folder" else 1):
        run = subprocess.run([sys.executable, "-m", "jaxflow.cli", "simulate", "--nz", "20",
                              "--quiet"], capture_output=True, text=True, timeout=300,
                             env=cache_env(tmp_path, setting), cwd=tmp_path)
        assert run.returncode == 0, run.stderr
        kept.append(sorted(cache.iterdir()) if cache.exists() else [])
    if setting == "folder":
        assert kept[0] and all(p.is_file() for p in kept[0])  # programs only, no .run-<pid>
        # the second run found every program it needed: it compiled none (a key that held the
        # process's own folder, as JAX's GPU tuning caches put there, would compile anew)
        assert kept[1] == kept[0]
    else:
        assert not kept[0] and not (tmp_path / "xdg").exists()


COMPILES = """
import os, sys
import jax
from jaxflow import cli
assert cli.compilation_cache() is not None
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.jit(lambda x: x + 1.0)(1.0).block_until_ready()
assert os.listdir(jax.config.jax_compilation_cache_dir)  # written to the process's own folder
if sys.argv[1] == "dies":
    os._exit(3)  # as a crash inside jaxlib would: no exit handlers run
"""


def test_a_process_that_dies_keeps_no_programs(tmp_path):
    # A process killed while writing a program (docs/warm_start.md) must not hand it to the next
    # run: its programs stay in its own folder .run-<pid>, which the next run removes, and the
    # next run, ending normally, keeps the program it compiled itself.
    cache, env = tmp_path / "cache", cache_env(tmp_path, "folder")
    died = subprocess.run([sys.executable, "-c", COMPILES, "dies"], env=env, timeout=300,
                          capture_output=True, text=True)
    assert died.returncode == 3, died.stderr
    left = list(cache.iterdir())
    assert len(left) == 1 and left[0].is_dir() and left[0].name.startswith(cli.RUN_PREFIX)
    ended = subprocess.run([sys.executable, "-c", COMPILES, "ends"], env=env, timeout=300,
                           capture_output=True, text=True)
    assert ended.returncode == 0, ended.stderr
    kept = list(cache.iterdir())
    assert kept and all(p.is_file() for p in kept)


def test_options_that_do_not_apply_and_a_layer_that_never_stops_are_said(tmp_path, capsys):
    # issue 14, item 4: a warning (one line on stderr) for an option the run ignores; theta >
    # delta without --t-end runs to a short horizon (10 s) with a warning, and the JSON's b(t) is
    # thinned to at most 20000 records (the 100 s run wrote 31 MB).
    out = tmp_path / "r.json"
    assert main(["simulate", "--rheology", "inviscid", "--nu", "1e-4", "--quiet", "--json",
                 str(out)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["jaxflow: warning: --nu does not apply to rheology 'inviscid' with scheme "
                   "'analytic'; ignored"]
    assert main(["simulate", "--theta", "27", "--quiet", "--json", str(out)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "never stops" in err[0] and "--t-end" in err[0]
    record = json.loads(out.read_text())
    assert record["numerics"]["t_end"] == 10.0 and record["t_stop"] is None
    # the rule b came from, "auto" resolved: S is one number here (S < 0: b of the steps)
    assert record["numerics"]["interface"] == "momentum"
    assert len(record["t"]) <= 20_001 and out.stat().st_size < 2e6


def test_simulate_writes_tidy_csv(tmp_path):
    # issue 14, item 2: b(t) as t,b up to the stop (the first record at rest ends it) and the
    # profiles as t,Z,U, one row per time and height, both with a comment header in SI units.
    import numpy as np

    out = tmp_path / "csv"
    assert main(["simulate", "--nz", "20", "--quiet", "--snapshots", "0,0.2", "--csv",
                 str(out), "--json", str(tmp_path / "r.json")]) == 0
    record = json.loads((tmp_path / "r.json").read_text())
    b = np.loadtxt(out / "b.csv", delimiter=",", skiprows=2)
    U = np.loadtxt(out / "U.csv", delimiter=",", skiprows=2)
    assert (out / "b.csv").read_text().splitlines()[1] == "t,b"
    assert b[-1, 0] >= record["t_stop"] > b[-2, 0] and b[-1, 1] == 0.02
    assert U.shape == (2 * 20, 3) and set(U[:, 0]) == {0.0, 0.2}
    np.testing.assert_allclose(U[20:, 2], record["profiles"][1]["U"], rtol=1e-8)


def test_figures_only_some(tmp_path):
    assert main(["figures", "--only", "table1", "--quiet", "--out", str(tmp_path / "f")]) == 0
    assert sorted(p.name for p in (tmp_path / "f").iterdir()) == ["figures.json", "table1.png"]
    assert main(["figures", "--only", "7", "--quiet", "--out", str(tmp_path / "g")]) == 2
    assert not (tmp_path / "g").exists()


def test_paths_inside_the_working_folder_are_shown_relative(tmp_path, monkeypatch):
    inside = tmp_path / "data" / "b.csv"
    inside.parent.mkdir()
    inside.write_text("t,b\n0,0.005\n")
    outside = tmp_path.parent / "elsewhere.csv"
    monkeypatch.chdir(tmp_path)
    assert shown(inside) == "data/b.csv" and shown("data/b.csv") == "data/b.csv"
    assert shown(outside) == str(outside)
