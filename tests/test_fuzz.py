"""Fuzzing (issue 7): the loaders and the command line meet mutated and random input.

Contract under test. Loaders (``load_dataset``, ``load_campaign``): they succeed or raise a
``ValueError`` whose message is one line and names the file. Command line (``jaxflow.cli.main``):
it succeeds (0), or ends with exit status 2 - argparse's ``SystemExit(2)`` or ``main`` returning 2
- and one error line on stderr, without a traceback and without leaving any output file behind.
Any other exception is a failure, and so is a warning (pytest runs with ``-W error``: a warning
would print a multi-line notice on stderr).

All runs are derandomized (the examples are a function of the test's source, so CI sees the same
ones) and use no example database (nothing is written to the repository).
"""

import contextlib
import io
import json
import os
import pathlib
import re
import shutil
import tempfile

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

import jaxflow
from jaxflow import figures, timegrid
from jaxflow.calibrate import load_campaign, load_dataset
from jaxflow.calibrate.data import SCENE_KEYS
from jaxflow.cli import build_parser, main

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATASETS = sorted(p.parent for p in (ROOT / "data").rglob("manifest.toml"))
# the bundled campaigns (calibration/ also holds a candidates file for jaxflow design)
CAMPAIGNS = sorted(p for p in (ROOT / "calibration").glob("*.toml")
                   if "[campaign]" in p.read_text())


def fuzz_settings(n):
    n = int(n * float(os.environ.get("JAXFLOW_FUZZ_SCALE", "1")))  # e.g. 10 for a deeper search
    # deadline=None: one example may compile a JAX program (about 1 s), which says nothing about
    # the code under test; too_slow: the CLI examples are slow by nature, not their generation.
    return settings(max_examples=n, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow])


# Example counts, for a budget of 60 s for this file and test_bad_input.py on two cores: measured
# 16 s on an idle machine and 43 s on one busy with other jobs. A loader example costs about 3 ms,
# so 300 each take about 1 s; a command-line example that gets past the checks runs a simulation
# (up to 0.6 s, mostly compiling), a third of them, so simulate gets 60; a calibration that runs
# costs about 2 s, one example in eight, so calibrate gets 20; figures (stubbed) costs
# milliseconds. JAXFLOW_FUZZ_SCALE=10 multiplies them all for a deeper search (run before
# committing: it found nothing beyond the reproducers at the end of this file).
LOADER_EXAMPLES = 300
SIMULATE_EXAMPLES = 60
CALIBRATE_EXAMPLES = 20
FIGURES_EXAMPLES = 40


# ---- mutations --------------------------------------------------------------------------------

# Values that a typo, a unit slip or a hostile file can put where a TOML value belongs.
TOML_VALUES = ["nan", "inf", "-inf", "-1", "0", "-0.0", "1e-320", "1e308", "1" + "0" * 400,
               "9223372036854775807", "true", '""', '"x"', '"linear"', '"mu-i"', '"\\u0000"',
               '"../"', "[]", "[1, 2]", "[1e-5]", '[0, "a"]', "{}", "{ initial = 1 }",
               "1979-05-27", "3", "24.0", "90", "4", "100001", "2.5"]
# Keys the loaders know (and near misses), to insert as new lines with a random value.
KEYS = sorted({*SCENE_KEYS, "dataset", "rheology", "scheme", "nz", "courant", "steps",
               "tolerance", "initial", "bounds", "theta_deg", "file", "sigma", "threshold",
               "time", "value", "name", "source", "synthetic", "location", "nuu", "delta"})
TOML_LINES = ["[fixed]", "[scene]", "[parameters]", "[optimizer]", "[campaign]", "[dataset]",
              "[[interface]]", "[[velocity]]", "[[stopping_time]]", "[[fact]]", "[parameters.nu]",
              '"a\\nb" = 1', "[fixed.h]", "x = ", "[", "nu = { initial = 1e-5 }", '"" = 1']
CSV_CELLS = ["nan", "inf", "-inf", "-1", "0", "1e400", "1e-320", "", " ", "x", "0x10", "1_0",
             "\u0661", "1e3", "0.5", "0.02", "5", "1000.1", "t", "Z"]
CSV_LINES = ["t,b", "Z,U", "T, B", "# comment", "", "1,2,3", "0.5", ",", "0.1;0.004",
             "0.1,0.004", "0.3,0.002", "1e9,0"]


@st.composite
def mutated(draw, original: bytes, toml: bool):
    """``original`` changed by a few byte, line or value edits, or replaced by random text.

    A few edits (at most 4 bytes, 3 lines or 3 values): the rest of the file stays valid, so the
    loader gets past its first checks to the one the edit breaks. Value edits, the ones that
    reach the range and consistency checks, are drawn twice as often. Random text is at most
    300 characters: the size of a small manifest, and enough for any of its structures.
    """
    kind = draw(st.sampled_from(["bytes", "lines", "values", "values", "text", "binary"]))
    if kind == "text":
        return draw(st.text(max_size=300)).encode()
    if kind == "binary":
        return draw(st.binary(max_size=300))
    if kind == "bytes":
        data = bytearray(original)
        for _ in range(draw(st.integers(1, 4))):
            at = draw(st.integers(0, len(data)))
            op = draw(st.sampled_from(["flip", "insert", "delete"]))
            if op == "flip" and at < len(data):
                data[at] ^= 1 << draw(st.integers(0, 7))
            elif op == "insert":
                data[at:at] = draw(st.binary(min_size=1, max_size=3))
            else:
                del data[at:at + draw(st.integers(1, 8))]
        return bytes(data)
    lines = original.decode().split("\n")
    if kind == "lines":
        pool = st.sampled_from(TOML_LINES if toml else CSV_LINES) | st.text(max_size=20)
        if toml:
            pool = pool | st.builds("{} = {}".format, st.sampled_from(KEYS),
                                    st.sampled_from(TOML_VALUES))
        for _ in range(draw(st.integers(1, 3))):
            at = draw(st.integers(0, len(lines) - 1))
            op = draw(st.sampled_from(["delete", "duplicate", "swap", "insert"]))
            if op == "delete":
                del lines[at]
            elif op == "duplicate":
                lines.insert(at, lines[at])
            elif op == "swap":
                other = draw(st.integers(0, len(lines) - 1))
                lines[at], lines[other] = lines[other], lines[at]
            else:
                lines.insert(at, draw(pool))
            if not lines:
                lines = [""]
        return "\n".join(lines).encode()
    # values: replace the value of a few assignments (TOML) or cells (CSV)
    for _ in range(draw(st.integers(1, 3))):
        if toml:
            slots = [i for i, line in enumerate(lines) if re.match(r"^\s*[\w.\"-]+\s*=", line)]
            at = draw(st.sampled_from(slots))
            key = lines[at].split("=", 1)[0]
            lines[at] = f"{key}= {draw(st.sampled_from(TOML_VALUES))}"
        else:
            slots = [i for i, line in enumerate(lines) if "," in line]
            at = draw(st.sampled_from(slots))
            cells = lines[at].split(",")
            cells[draw(st.integers(0, len(cells) - 1))] = draw(
                st.sampled_from(CSV_CELLS) | st.text(max_size=8))
            lines[at] = ",".join(cells)
    return "\n".join(lines).encode()


def assert_one_line_value_error_or_success(load, target, named):
    """Run ``load(target)``: success, or a one-line ValueError naming ``named``."""
    try:
        load(target)
    except ValueError as err:
        message = str(err)
        assert len(message.splitlines()) == 1 and "\n" not in message, repr(message)
        assert str(named) in message, message
        assert type(err) is ValueError, type(err)  # not a UnicodeDecodeError or TOMLDecodeError
        located = re.match(r"(/\S+?):(\d+): ", message)  # "file:line: ..." names a real line
        if located and os.path.isfile(located.group(1)):
            raw = pathlib.Path(located.group(1)).read_bytes()
            n_lines = len(re.split(rb"\r\n|\r|\n", raw))  # the most any reader can count
            assert 1 <= int(located.group(2)) <= n_lines, message


@st.composite
def dataset_edit(draw):
    """(data set folder, file name in it, new contents) for one file of a bundled set."""
    folder = draw(st.sampled_from(DATASETS))
    name = draw(st.sampled_from(sorted(p.name for p in folder.iterdir())))
    original = (folder / name).read_bytes()
    return folder, name, draw(mutated(original, toml=name.endswith(".toml")))


@fuzz_settings(LOADER_EXAMPLES)
@given(dataset_edit())
def test_data_loader_survives_mutated_files(edit):
    folder, name, contents = edit
    with tempfile.TemporaryDirectory() as tmp:
        copy = pathlib.Path(tmp) / folder.name
        shutil.copytree(folder, copy)
        (copy / name).write_bytes(contents)
        assert_one_line_value_error_or_success(load_dataset, copy, copy)


@st.composite
def campaign_edit(draw):
    """A bundled campaign pointing at its real data set (by absolute path), then mutated."""
    path = draw(st.sampled_from(CAMPAIGNS))
    text = path.read_text()
    dataset = re.search(r'dataset = "([^"]+)"', text).group(1)
    text = text.replace(dataset, str((path.parent / dataset).resolve()))
    return path.name, draw(mutated(text.encode(), toml=True))


@contextlib.contextmanager
def written(name, contents):
    """A mutated campaign written as ``name`` in a temporary folder; yields its path."""
    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / name
        path.write_bytes(contents)
        yield path


@fuzz_settings(LOADER_EXAMPLES)
@given(campaign_edit())
def test_campaign_loader_survives_mutated_files(edit):
    with written(*edit) as path:
        assert_one_line_value_error_or_success(load_campaign, path, path)


def test_the_mutations_reach_past_the_first_check():
    # A fuzzer whose inputs all fail on the first line tests nothing: the value edits must also
    # produce files that load, and errors from several different checks.
    @fuzz_settings(150)
    @given(campaign_edit())
    def collect(edit):
        with written(*edit) as path:
            try:
                load_campaign(path)
                outcomes.add("loaded")
            except ValueError as err:
                outcomes.add(re.sub(r"^\S+: ", "", str(err))[:25])

    outcomes = set()
    collect()
    # 150 examples: 10 distinct outcomes is a low bar (the first run saw several dozen)
    assert "loaded" in outcomes and len(outcomes) >= 10, outcomes


# ---- the command line -------------------------------------------------------------------------

def _subcommands():
    """{command: {option: action}} for the options of each subcommand of the real parser."""
    parser = build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a.choices, dict)]
    return {name: {a.option_strings[-1]: a for a in p._actions
                   if a.option_strings and a.dest != "help"}
            for name, p in sub.choices.items()}


OPTIONS = _subcommands()
PATH_OPTIONS = {"--json", "--plot", "--out"}
# Values for any option that takes one: numbers that parse but no range admits (NaN,
# infinities, signs, zero, subnormal, huge, overflowing to inf, an Arabic-Indic digit that
# float() accepts) and text that does not parse (empty, blank, words, separators, dashes).
BAD_NUMBERS = ["nan", "NaN", "inf", "-inf", "-1", "-1e-5", "0", "-0", "1e-300", "5e-324",
               "1e300", "1e400", "1" + "0" * 40, "\u0663", "90", "1e5"]
BAD_TEXT = ["", " ", "abc", "1,2", "0x10", "--", "-", "1e", "0,0.01", "1.5.2", "None"]
BAD = BAD_NUMBERS + BAD_TEXT
# --nz and --t-end keep every simulation small: cheap valid values, or any of BAD that is not
# a valid one (a larger nz or t_end only costs time: jaxflow.plan checks them like the others).
SMALL_ONLY = {"--nz": ["4", "5", "8", "12"], "--t-end": ["0.001", "0.005", "0.02"]}
# Valid values for the remaining numeric options: the default, half and double (double theta
# exceeds delta: a layer without a static part), and for --snapshots a list inside the run.
SNAPSHOTS = ["0", "0,0.001", "0.0005,0.001,0.002", ""]
# Paths for the output options, relative to the example's own empty working folder, where
# "file" exists as a regular file before the run.
PATHS = ["out.json", "out.png", "sub/dir/out", "sub/", ".", "", "file", "file/inside",
         "line\nbreak.json", "sp ace.png", "d\u00e9.json", "out"]
# Per run, at most this many simulation steps: enough for any run of SMALL_ONLY cells and
# times (400 steps, or about 1e5 for the moving-interface scheme at --dt-max 1e-7); larger plans
# come from cost options (--dt-max 1e-12, --record-every 1e9, --courant 1e-300) and are skipped.
MAX_FUZZ_STEPS = 200_000


def good_values(option, action):
    if option in SMALL_ONLY:
        return SMALL_ONLY[option]
    if option in PATH_OPTIONS:
        return PATHS
    if option == "--snapshots":
        return SNAPSHOTS
    if action.choices:
        return sorted(action.choices)
    if isinstance(action.default, (int, float)) and not isinstance(action.default, bool):
        return [str(action.type(f * action.default)) for f in (1, 0.5, 2)]
    return BAD  # no default to go by


def bad_values(option, action, pool):
    if option in SMALL_ONLY:  # only invalid ones: a valid large value would be a long run
        return [v for v in pool if v not in SMALL_ONLY[option] and not _larger_valid(option, v)]
    if action.choices:
        return ["", "LINEAR", "x", "1", *pool[:4]]
    return pool


def _larger_valid(option, value):
    """True for a value of --nz / --t-end that would make a larger run than SMALL_ONLY's."""
    try:
        v = float(value)
    except ValueError:
        return False
    if option == "--nz":
        return value.strip().isdigit() and v >= 4
    return 0.0 < v < float("inf")


@st.composite
def option(draw, name, action, good=3):
    """[name] or [name, value]: a valid value ``good`` times in good + 4, else a bad number
    (twice as often: it gets past the parser to the range checks), bad text or random text."""
    group = [name]
    if action.nargs != 0:
        kind = draw(st.sampled_from(["good"] * good + ["number", "number", "text", "random"]))
        if kind == "good":
            group.append(draw(st.sampled_from(good_values(name, action))))
        elif kind == "random":
            group.append(draw(st.text(max_size=6)))
        else:
            pool = BAD_NUMBERS if kind == "number" else BAD_TEXT
            group.append(draw(st.sampled_from(bad_values(name, action, pool))))
    return group


@st.composite
def command_line(draw, command):
    """[command, options...]: real option names, now and then abbreviated or misspelt."""
    options = OPTIONS[command]
    groups = [draw(option(name, options[name]))
              for name in draw(st.lists(st.sampled_from(sorted(options)), max_size=6))]
    if command == "simulate":  # always present, so that every run is small; mostly valid, or
        for name in SMALL_ONLY:  # few examples would get past them to the rest
            groups.insert(draw(st.integers(0, len(groups))),
                          draw(option(name, options[name], good=36)))
    for group in groups:
        spelling = draw(st.sampled_from(["exact"] * 8 + ["abbreviated", "misspelt"]))
        group[0] = {"exact": group[0], "abbreviated": group[0][:4],
                    "misspelt": group[0] + "x"}[spelling]
    argv = [word for group in groups for word in group]
    if draw(st.integers(0, 7)) == 0:  # a stray word, one time in eight
        argv.insert(draw(st.integers(0, len(argv))), draw(st.sampled_from(BAD)))
    return [command, *argv]


def run_cli(argv, folder):
    """(exit code, stderr) of main(argv) run in ``folder``."""
    err = io.StringIO()
    with contextlib.chdir(folder), contextlib.redirect_stderr(err), \
            contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(argv)
        except SystemExit as exit_:
            code = exit_.code
    return code, err.getvalue()


def files_under(folder):
    return sorted(str(p.relative_to(folder)) for p in pathlib.Path(folder).rglob("*")
                  if not p.is_dir())


def check_outcome(argv, code, stderr, folder, inputs):
    """The contract of the command line, for one finished run."""
    event(f"exit {code}" + (f": {stderr.strip().splitlines()[-1].split(': error: ')[-1][:30]}"
                            if code else ""))  # shown by pytest --hypothesis-show-statistics
    assert "Traceback" not in stderr, stderr
    assert code in (0, 2), (code, stderr)
    left = files_under(folder)
    assert not [f for f in left if ".jaxflow-" in f], left  # no staging file, ever
    if code == 2:
        lines = stderr.rstrip("\n").split("\n")
        errors = [line for line in lines if ": error: " in line]
        assert len(errors) == 1 and lines[-1] == errors[0], stderr
        assert lines[-1].startswith("jaxflow"), stderr
        if "--quiet" in argv:
            assert len(lines) == 1, stderr
        assert left == inputs, left  # nothing written on failure
        return
    args = build_parser().parse_args(argv[:])
    for option in ("json", "plot"):
        path = getattr(args, option, None)
        if path:
            written = (pathlib.Path(folder) / path).read_bytes()
            if option == "json":
                json.loads(written)
            else:
                assert written.startswith(b"\x89PNG"), path


def prepare(folder):
    (pathlib.Path(folder) / "file").write_text("an existing file\n")
    return files_under(folder)


def cheap_plans_only(plan):
    """jaxflow.plan, skipping (hypothesis.assume) a plan with more than MAX_FUZZ_STEPS steps."""
    def guarded(*args, **kwargs):
        p = plan(*args, **kwargs)
        assume(p.n_steps <= MAX_FUZZ_STEPS)
        return p
    return guarded


@fuzz_settings(SIMULATE_EXAMPLES)
@given(command_line("simulate"))
def test_simulate_command_line(argv):
    with tempfile.TemporaryDirectory() as tmp, pytest.MonkeyPatch.context() as mp:
        guarded = cheap_plans_only(timegrid.plan)
        mp.setattr(jaxflow, "plan", guarded)  # as cli.run_simulate calls it, jf.plan
        mp.setattr(timegrid, "plan", guarded)
        inputs = prepare(tmp)
        code, stderr = run_cli(argv, tmp)
        check_outcome(argv, code, stderr, tmp, inputs)


def stub_figure(out):
    """A stand-in for the paper's figures (30 s): one tiny PNG, so that --out is what is fuzzed."""
    path = os.path.join(out, "stub.png")
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n")
    return {"png": path}


@fuzz_settings(FIGURES_EXAMPLES)
@given(command_line("figures"))
def test_figures_command_line(argv):
    with tempfile.TemporaryDirectory() as tmp, pytest.MonkeyPatch.context() as mp:
        mp.setattr(figures, "ALL", {"stub": stub_figure})
        inputs = prepare(tmp)
        code, stderr = run_cli(argv, tmp)
        check_outcome(argv, code, stderr, tmp, inputs)
        if code == 0:
            out = pathlib.Path(tmp) / build_parser().parse_args(argv).out
            assert {"figures.json", "stub.png"} <= set(os.listdir(out))


TINY_SET = """[dataset]
name = "tiny"
source = "fuzz test"
synthetic = true
[[stopping_time]]
theta_deg = 22.0
value = 1.0
sigma = 0.1
"""
# nz = 4 and no step: the cheapest campaign that still compiles and writes a record and a plot.
TINY_CAMPAIGN = """[campaign]
dataset = "tiny"
nz = 4
[parameters]
delta_deg = { initial = 26.0, bounds = [25.0, 27.0] }
[fixed]
nu = 1e-3
[optimizer]
steps = 0
"""
CAMPAIGN_ARGS = ["tiny.toml", "bad.toml", "missing.toml", ".", "", "tiny", "file", "line\nbreak"]


@st.composite
def calibrate_line(draw):
    argv = draw(command_line("calibrate"))
    argv.insert(1, draw(st.sampled_from(CAMPAIGN_ARGS)))
    if draw(st.booleans()):  # without --quiet the progress lines come first
        argv.append("--quiet")
    return argv


@fuzz_settings(CALIBRATE_EXAMPLES)
@given(calibrate_line())
def test_calibrate_command_line(argv):
    with tempfile.TemporaryDirectory() as tmp:
        folder = pathlib.Path(tmp)
        (folder / "tiny").mkdir()
        (folder / "tiny" / "manifest.toml").write_text(TINY_SET)
        (folder / "tiny.toml").write_text(TINY_CAMPAIGN)
        (folder / "bad.toml").write_text(TINY_CAMPAIGN.replace("nz = 4", "nz = 3"))
        inputs = prepare(tmp)
        code, stderr = run_cli(argv, tmp)
        check_outcome(argv, code, stderr, tmp, inputs)


# ---- bugs the fuzzers found outside the loaders (now fixed): minimal reproducers ---------------

def run_quietly(argv, folder):
    code, stderr = run_cli(argv, folder)
    return code, stderr.strip().split("\n")


def test_figures_into_a_new_nested_folder(tmp_path, monkeypatch):
    monkeypatch.setattr(figures, "ALL", {"stub": stub_figure})
    code, _ = run_quietly(["figures", "--out", "new/figs", "--quiet"], tmp_path)
    assert code == 0 and (tmp_path / "new" / "figs" / "figures.json").exists()


def test_simulate_json_path_with_a_trailing_slash(tmp_path):
    code, err = run_quietly(["simulate", "--nz", "4", "--t-end", "0.001", "--json", "sub/",
                             "--quiet"], tmp_path)
    assert code == 2 and len(err) == 1


@pytest.mark.filterwarnings("error")
def test_simulate_plot_without_snapshots(tmp_path):
    code, _ = run_quietly(["simulate", "--nz", "4", "--t-end", "0.001", "--snapshots", "",
                           "--plot", "p.png", "--quiet"], tmp_path)
    assert code in (0, 2)


def test_moving_interface_with_a_tiny_dt_max(tmp_path):
    code, err = run_quietly(["simulate", "--scheme", "moving-interface", "--dt-max", "1e-300",
                             "--nz", "4", "--t-end", "0.001", "--quiet"], tmp_path)
    assert code == 2 and len(err) == 1


def test_record_every_cannot_exceed_the_step_limit():
    scene = jaxflow.Scene.from_degrees(22.0, 26.0, rheology=jaxflow.ConstantViscosity(5e-5))
    try:
        plan = jaxflow.plan(scene, nz=8, t_end=0.01, record_every=10**9)
    except ValueError:
        return  # refused: fine
    assert plan.n_steps <= timegrid.MAX_STEPS, plan.n_steps


def test_an_unrecognized_argument_with_a_newline(tmp_path):
    code, err = run_quietly(["simulate", "--quiet", "a\nb"], tmp_path)
    assert code == 2 and len(err) == 1, err


def test_resume_message_with_a_newline_in_the_path(tmp_path):
    (tmp_path / "tiny").mkdir()
    (tmp_path / "tiny" / "manifest.toml").write_text(TINY_SET)
    (tmp_path / "tiny.toml").write_text(TINY_CAMPAIGN)
    code, err = run_quietly(["calibrate", "tiny.toml", "--json", "a\nb.json", "--resume",
                             "--quiet"], tmp_path)
    assert code == 2 and len(err) == 1, err


# ---- output paths and checkpoints (issue 15) -----------------------------------------------------

# A path check or a checkpoint load costs about a millisecond; a refused command line about 5 ms
# (it loads the campaign first).
PATH_EXAMPLES = 200
CHECKPOINT_EXAMPLES = 200
COLLISION_CLI_EXAMPLES = 25


def path_folder(folder):
    """Inputs (a campaign, a data set), spellings of them (symlink, hard link, ..), new names,
    and paths that are no files: {spelling: the file it names, or None for new files}."""
    folder = pathlib.Path(folder)
    (folder / "ds").mkdir()
    (folder / "sub").mkdir()
    for name, text in (("c.toml", TINY_CAMPAIGN), ("ds/manifest.toml", TINY_SET),
                       ("ds/b.csv", "t,b\n0.1,0.004\n")):
        (folder / name).write_text(text)
    os.symlink("c.toml", folder / "link.json")
    os.symlink("sub/new.json", folder / "dangling.json")  # a link to a file not yet written
    os.symlink("loop", folder / "loop")
    os.link(folder / "ds" / "b.csv", folder / "hard.csv")
    os.mkfifo(folder / "fifo")
    return ("c.toml", "ds/manifest.toml", "ds/b.csv")


OUTPUT_SPELLINGS = ["c.toml", "./c.toml", "sub/../c.toml", "link.json", "ds/b.csv",
                    "ds/./manifest.toml", "hard.csv", "ds/../hard.csv", "a.json", "a.png",
                    "./a.json", "sub/a.json", "sub/../a.json", "sub/new.json", "dangling.json",
                    "new/deep/x.json", "b.json", "sub/b.png", "./sub/c.png", "new/x.png",
                    "loop", "fifo", "", "sub", "sub/", "ds/", "c.toml/x"]


def expected_refusal(folder, outputs, inputs):
    """The oracle: True when an output is not a writable regular file, or two of the outputs and
    inputs are one file (os.path.samefile for existing files, the resolved path for new ones)."""
    def key(path):
        full = os.path.join(folder, path)
        if os.path.exists(full):
            st = os.stat(full)
            return ("file", st.st_dev, st.st_ino)
        return ("new", os.path.realpath(full))
    for path in outputs:
        full = os.path.join(folder, path)
        if (path == "" or path.endswith("/") or os.path.isdir(full) or path in ("loop", "fifo")
                or path == "c.toml/x"):
            return True
    keys = [key(p) for p in (*inputs, *outputs)]
    return len(set(keys)) < len(keys)


@fuzz_settings(PATH_EXAMPLES)
@given(st.lists(st.sampled_from(OUTPUT_SPELLINGS), min_size=1, max_size=2))
def test_output_collisions_are_refused(outputs):
    from jaxflow._files import check_outputs

    with tempfile.TemporaryDirectory() as tmp, contextlib.chdir(tmp):
        inputs = path_folder(tmp)
        before = files_under(tmp)
        refuse = expected_refusal(tmp, outputs, inputs)
        event("refused" if refuse else "accepted")
        try:
            targets = check_outputs([(f"--out{k}", p) for k, p in enumerate(outputs)],
                                    [("input", p) for p in inputs])
        except ValueError as err:
            assert refuse, (outputs, str(err))
            assert len(str(err).splitlines()) == 1, str(err)
        else:
            assert not refuse, outputs
            for path, final in zip(outputs, targets, strict=True):  # symlinks resolved
                assert not os.path.islink(final) and final == os.path.realpath(path)
        assert files_under(tmp) == before  # checking writes nothing


@st.composite
def colliding_line(draw):
    """calibrate with --json and --plot of which one names an input or both the same file."""
    same = {"c.toml": ["c.toml", "./c.toml", "sub/../c.toml", "link.json"],
            "ds/b.csv": ["ds/b.csv", "hard.csv", "ds/../hard.csv"],
            "ds/manifest.toml": ["ds/manifest.toml", "ds/./manifest.toml"],
            "a.json": ["a.json", "./a.json", "sub/../a.json"]}
    group = draw(st.sampled_from(sorted(same)))
    first, second = (draw(st.sampled_from(same[group])) for _ in range(2))
    if group != "a.json" and draw(st.booleans()):
        second = draw(st.sampled_from(["r.json", "r.png", "sub/r.png"]))  # only one collides
    pair = [first, second] if draw(st.booleans()) else [second, first]
    argv = ["calibrate", "c.toml", "--json", pair[0], "--plot", pair[1], "--quiet"]
    if draw(st.booleans()):
        argv.append("--resume")
    return argv


@fuzz_settings(COLLISION_CLI_EXAMPLES)
@given(colliding_line())
def test_calibrate_refuses_colliding_outputs(argv):
    import jaxflow.calibrate

    def forbidden(*args, **kwargs):
        raise AssertionError("the fit started before the output paths were checked")

    with tempfile.TemporaryDirectory() as tmp, pytest.MonkeyPatch.context() as mp:
        mp.setattr(jaxflow.calibrate, "calibrate", forbidden)
        path_folder(tmp)
        (pathlib.Path(tmp) / "c.toml").write_text(TINY_CAMPAIGN.replace('"tiny"', '"ds"'))
        (pathlib.Path(tmp) / "ds" / "manifest.toml").write_text(
            TINY_SET + '[[interface]]\ntheta_deg = 22.0\nfile = "b.csv"\nsigma = 1e-4\n')
        before = {p: (pathlib.Path(tmp) / p).read_bytes() for p in files_under(tmp)
                  if p not in ("loop", "fifo", "dangling.json")}
        code, stderr = run_cli(argv, tmp)
        assert code == 2 and "is the same file as" in stderr, stderr
        assert len(stderr.strip().split("\n")) == 1, stderr
        after = {p: (pathlib.Path(tmp) / p).read_bytes() for p in files_under(tmp)
                 if p not in ("loop", "fifo", "dangling.json")}
        assert after == before


@pytest.fixture(scope="module")
def checkpoint_bytes():
    """(bytes of a valid checkpoint of two parameters at step 2, its optimiser state template,
    the digests it was made with)."""
    import jax.numpy as jnp
    import optax

    from jaxflow.calibrate import fit

    template = fit._init(optax.lbfgs(), jnp.zeros(2))
    stamp = {"campaign file": "0" * 64, "setting nz": "1" * 64}
    history = [{"step": k, "misfit": 10.0 / k, "parameters": {"nu": 1e-5, "delta_deg": 26.0}}
               for k in (1, 2)]
    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / "r.json.checkpoint.npz"
        fit._save_checkpoint(path, jnp.asarray([0.1, -0.2]), template, 2, history, stamp, 3.5)
        return path.read_bytes(), template, stamp


ARRAY_VALUES = [np.array(2), np.array(-1), np.array(10**12), np.array(2.5), np.array("x"),
                np.array("[]"), np.array('{"a": 1}'), np.array([]), np.ones(2), np.ones((3, 3)),
                np.array([np.nan, 0.0]), np.array([True, False]), np.array([1 + 2j, 0j]),
                np.array(None, dtype=object), np.array([b"ab"]), np.zeros(2, np.int8)]


@st.composite
def checkpoint_garbage(draw, original):
    """Bytes that a kill, a disk or another program can leave where a checkpoint belongs."""
    kind = draw(st.sampled_from(["binary", "bytes", "truncated", "arrays", "arrays"]))
    if kind == "binary":
        return draw(st.binary(max_size=600))
    if kind == "truncated":
        return original[:draw(st.integers(0, len(original)))]
    if kind == "bytes":  # bit flips: in the zip structure, or in the arrays (a CRC error)
        data = bytearray(original)
        for _ in range(draw(st.integers(1, 4))):
            data[draw(st.integers(0, len(data) - 1))] ^= 1 << draw(st.integers(0, 7))
        return bytes(data)
    with np.load(io.BytesIO(original)) as data:
        arrays = {k: data[k] for k in data.files}
    for _ in range(draw(st.integers(1, 3))):
        key = draw(st.sampled_from(sorted(arrays) + ["extra"]))
        if draw(st.booleans()) and key in arrays:
            del arrays[key]
        else:
            arrays[key] = draw(st.sampled_from(ARRAY_VALUES))
    out = io.BytesIO()
    np.savez(out, **arrays)
    return out.getvalue()


def test_checkpoint_loader_survives_garbage(checkpoint_bytes):
    from jaxflow.calibrate import fit

    original, template, stamp = checkpoint_bytes
    names = ("nu", "delta_deg")

    @fuzz_settings(CHECKPOINT_EXAMPLES)
    @given(checkpoint_garbage(original))
    def load(contents):
        with tempfile.TemporaryDirectory() as tmp:
            path = pathlib.Path(tmp) / "r.json.checkpoint.npz"
            path.write_bytes(contents)
            try:
                x, state, step, history, elapsed, _ = fit._load_checkpoint(
                    path, template, names, stamp, 10)
            except ValueError as err:
                message = str(err)
                assert type(err) is ValueError and len(message.splitlines()) == 1, message
                assert str(path) in message, message
                event(re.sub(r"^.*?npz:? ", "", message)[:30])
                return
            event("loaded")
            assert x.shape == (2,) and np.isfinite(np.asarray(x)).all()
            assert 0 <= step <= 10 and len(history) == step and elapsed >= 0.0

    load()
    # the unchanged bytes load: the fuzzer edits a real checkpoint, not one the loader refuses
    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / "c.npz"
        path.write_bytes(original)
        assert fit._load_checkpoint(path, template, names, stamp, 10)[2] == 2


# ---- end and observation times (issue 15, defect 1) --------------------------------------------

@fuzz_settings(300)
@given(t_end=st.floats(1e-3, 3.0), fractions=st.lists(st.floats(0.0, 1.0), max_size=4),
       nz=st.sampled_from([20, 50, 200]), scheme=st.sampled_from(["projection", "analytic"]),
       every=st.sampled_from([1, 7, 64]))
def test_every_end_and_observation_time_in_range_is_planned(t_end, fractions, nz, scheme, every):
    # A plan must accept every time in [0, t_end], t_end itself included, as a profile or a
    # sample time, and reach it: n_steps dt >= t_end. Before, n_steps * dt could round below
    # t_end and the end time was refused as out of range (81 of 1516 end times at nz = 200).
    times = (0.0, *(f * t_end for f in fractions), t_end)
    scene = jaxflow.Scene.from_degrees(
        22.0, 26.0, rheology=jaxflow.Inviscid() if scheme == "analytic"
        else jaxflow.ConstantViscosity(5e-5))
    plan = timegrid.plan(scene, nz=nz, t_end=t_end, snapshots=times, samples=times,
                         record_every=every)
    assert plan.scheme == scheme
    assert plan.n_steps * plan.dt >= t_end * (1.0 - 1e-15)
    assert plan.snapshot_times[-1] == t_end and plan.sample_times[-1] == t_end


def test_the_reported_end_times_are_simulated():
    # The reproducers of the issue: end times that were refused at nz = 200 on the default scene,
    # with a profile at the end; the profile at t_end is the run's last state.
    scene = jaxflow.Scene.from_degrees(22.0, 26.0)
    for t_end in (0.11, 0.23, 0.46, 0.85, 0.92, 0.93):
        sol = jaxflow.simulate(scene, nz=200, t_end=t_end, snapshots=(0.0, t_end))
        assert float(sol.snapshot_times[-1]) == t_end
        assert np.all(np.isfinite(np.asarray(sol.U)))
