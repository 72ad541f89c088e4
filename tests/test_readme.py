"""Every command of README.md runs: its Python example as printed, its shell commands as printed
where that takes seconds, the others parsed by the command line and run in a reduced form (the
reduction is named next to each). A command added to README without a way to run it here fails
test_every_readme_command_has_a_runner.

The two Quick-start commands run verbatim in CI (.ci/run reads them from the README); the
calibration one runs verbatim here too.
"""

import json
import os
import pathlib
import re
import shlex
import shutil

import pytest

from jaxflow.cli import build_parser, main

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
TEXT = README.read_text()
FENCED = re.compile(r"```(\w*)\n(.*?)```", flags=re.S)
MAX_LINES = 150  # issue 14: the README stays one screenful of reference, the rest is in docs/


def quick_start():
    """The lines of the first fenced block after '## Quick start', as .ci/run reads them."""
    section = TEXT.split("## Quick start", 1)[1]
    return [line for line in FENCED.search(section).group(2).splitlines() if line.strip()]


def commands():
    """Every shell command in the README: the lines of the non-Python fenced blocks and the
    inline code spans that start with a program (jaxflow, python, pip), split at '&&'."""
    found = []
    for lang, body in FENCED.findall(TEXT):
        if lang != "python":
            found += [line.strip() for line in body.splitlines() if line.strip()]
    outside = FENCED.sub("", TEXT)
    found += [span for span in re.findall(r"`([^`\n]+)`", outside)
              if re.match(r"(jaxflow|python|pip) ", span)]
    parts = [part.strip() for line in found for part in line.split("&&")]
    return list(dict.fromkeys(parts))


def results_table_campaigns():
    """The campaign names of the README's committed-results table."""
    return re.findall(r"^\| `(\w+)` \|", TEXT, flags=re.M)


def test_readme_is_at_most_150_lines():
    assert len(TEXT.splitlines()) <= MAX_LINES


def test_readme_python_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", TEXT, flags=re.S)
    assert blocks, "README has no python example"
    namespace = {}
    for block in blocks:
        exec(compile(block, str(README), "exec"), namespace)
    assert namespace["sol"].scheme == "projection"
    assert float(namespace["d_nu"]) == float(namespace["d_nu"])  # finite, not NaN


def placeholders(command):
    """The README's synopses (CAMPAIGN.toml, [--json PATH], NAME) as runnable argument lists,
    one per campaign where NAME stands for each of the results table."""
    command = re.sub(r"\[([^\]]+)\]", r"\1", command)  # optional parts: all given
    command = command.replace("CAMPAIGN.toml", "calibration/quickstart.toml")
    command = command.replace("--plot PATH", "--plot out.png").replace("PATH", "out.json")
    names = results_table_campaigns() if "NAME" in command else [None]
    return [shlex.split(command.replace("NAME", name) if name else command) for name in names]


def runner(command):
    """How this file runs ``command`` (the test that runs it), or None."""
    words = command.split()
    quick = [part.strip() for line in quick_start() for part in line.split("&&")]
    if command in quick and words[0] in ("pip", "python"):
        return "CI (.ci/run)"  # installing and the whole suite: verbatim in CI only
    if words[:2] == ["jaxflow", "simulate"]:
        return "test_readme_simulate_command_runs_as_printed"
    if words[:2] == ["jaxflow", "figures"]:
        return "test_readme_figures_command_runs_one_figure"
    if words[:2] == ["jaxflow", "calibrate"]:
        return "test_readme_calibrate_commands"
    if words[:2] == ["jaxflow", "bench"]:
        return "test_readme_bench_command"
    if words[0] == "python" and words[1].endswith(".py"):
        return "test_readme_scripts_import_and_plan"
    return None


def test_every_readme_command_has_a_runner():
    found = commands()
    assert len(found) >= 8, found  # the README's commands were found at all
    missing = [c for c in found if runner(c) is None]
    assert not missing, f"README commands no test runs: {missing}"
    # every jaxflow command parses as printed (synopses with their placeholders filled in)
    parser = build_parser()
    for command in found:
        if command.startswith("jaxflow "):
            for argv in placeholders(command):
                parser.parse_args(argv[1:])


def test_ci_runs_the_quick_start_verbatim():
    # .ci/run executes exactly two Quick-start lines, read from the README with this awk
    # program; the same two are found here
    ci = (ROOT / ".ci" / "run").read_text()
    assert "awk '/^## Quick start/{q=1; next} q && /^```/{n++; next} q && n==1 && NF' README.md" \
        in ci
    assert 'bash -c "${quick[0]}"' in ci and 'bash -c "${quick[1]}"' in ci
    lines = quick_start()
    assert len(lines) == 2
    assert lines[0].startswith("pip install . && jaxflow calibrate ")
    assert "python -m pytest" in lines[1]


def in_copy(tmp_path, *folders):
    """tmp_path holding copies of the repository ``folders``: a command's relative paths then
    resolve as in a checkout, and its outputs land in tmp_path."""
    for folder in folders:
        shutil.copytree(ROOT / folder, tmp_path / folder)
    return tmp_path


def test_readme_simulate_command_runs_as_printed(tmp_path, monkeypatch):
    (command,) = [c for c in commands() if c.startswith("jaxflow simulate")]
    monkeypatch.chdir(tmp_path)
    assert main(shlex.split(command)[1:] + ["--quiet"]) == 0
    record = json.loads((tmp_path / "results" / "simulation.json").read_text())
    # the README says: the paper's default scene until the layer stops (Table 1 context: 0.78 s)
    assert record["scene"]["theta_deg"] == pytest.approx(22.0)
    assert 0.5 < record["t_stop"] < 1.4
    assert (tmp_path / "results" / "simulation.png").read_bytes()[:4] == b"\x89PNG"


def test_readme_figures_command_runs_one_figure(tmp_path, monkeypatch):
    # reduced: --only table1 (the full set takes minutes, timed in docs/warm_start.md)
    (command,) = [c for c in commands() if c.startswith("jaxflow figures")]
    monkeypatch.chdir(tmp_path)
    assert main(shlex.split(command)[1:] + ["--only", "table1", "--quiet"]) == 0
    assert sorted(os.listdir(tmp_path / "figures")) == ["figures.json", "table1.png"]


def test_readme_calibrate_commands(tmp_path, monkeypatch):
    from jaxflow.calibrate import load_campaign
    from jaxflow.calibrate.diagnose import GRID_SHIFT_LIMIT

    # the Quick-start fit, verbatim but for --quiet (about 20 s, mostly compilation)
    quick = quick_start()[0].split("&&")[1].split()
    in_copy(tmp_path, "calibration", "data")
    monkeypatch.chdir(tmp_path)
    assert main(quick[1:] + ["--quiet"]) == 0
    record = json.loads((tmp_path / "results" / "calibration.json").read_text())
    # the README's claim: nu and delta of the twin (5e-5 m^2/s, 26 deg) recovered; on the coarse
    # Quick-start grid (nz = 40) the bias is a few error bars: 10% and 0.5 deg are far outside it
    assert record["parameters"]["nu"] == pytest.approx(5e-5, rel=0.1)
    assert record["parameters"]["delta_deg"] == pytest.approx(26.0, abs=0.5)
    assert (tmp_path / "results" / "calibration.png").exists()
    # and its grid check: with windows of b (its interface_window = 1.5) the fit moves
    # by less than GRID_SHIFT_LIMIT sd at nz = 80 (0.33 sd in delta, 0.24 in nu measured; 3.4 in
    # delta with b at the data times), so no grid warning
    assert record["grid_check"]["nz"] == 80
    assert all(abs(v) < GRID_SHIFT_LIMIT for v in record["grid_check"]["shift_in_sd"].values())
    assert not any(w.startswith("at nz = 80 the best fit moves") for w in record["warnings"])
    # reduced: the committed campaigns of the results table load, and their records exist (their
    # fits take up to a minute each; calibration/results/*.log keep those runs)
    names = results_table_campaigns()
    assert names and "wpd_twin" in names
    for name in names:
        campaign = load_campaign(tmp_path / "calibration" / f"{name}.toml")
        result = json.loads((ROOT / "calibration" / "results" / f"{name}.json").read_text())
        assert set(result["parameters"]) == set(campaign.names)


def test_readme_bench_command():
    # reduced: parsed only here; tests/test_batch.py runs `jaxflow bench --quick --json` (the
    # README's full form repeats each timing and takes minutes)
    (command,) = [c for c in commands() if c.startswith("jaxflow bench")]
    args = build_parser().parse_args(shlex.split(command)[1:])
    assert args.command == "bench" and not args.quick
    assert "--quick" in (ROOT / "tests" / "test_batch.py").read_text()


def test_readme_scripts_import_and_plan():
    # reduced: each script's module imports (its jaxflow names exist) and has its main(); a full
    # run takes minutes (docs/validation.md says how long it took)
    import importlib.util

    scripts = {c.split()[1] for c in commands() if c.startswith("python ") and ".py" in c}
    assert scripts, "no scripts found"
    for script in scripts:
        path = ROOT / script
        spec = importlib.util.spec_from_file_location(path.stem, path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        assert callable(module.main), script
