"""Attacks on the command line and the API (issue 15): each test is the reproducer of a defect.

Fault classes (counted in docs/fault_classes.md): bad paths (outputs over each other, over the
inputs, through symlinks, onto devices and FIFOs, empty), kills (Ctrl-C, a kill while plotting, a
checkpoint of another campaign or no checkpoint at all), disk full, extremes (values that make
the misfit, the planner or the profile overflow), bad campaigns and bad data.

The contract is the command line's: exit 0, or exit 2 (130 for Ctrl-C) with one line on stderr
and no traceback; no output that overwrites an input or another output; no file left half
written; no record that holds NaN or says it converged when it did not.
"""

import contextlib
import errno
import io
import json
import os
import pathlib
import shutil
import signal
import stat
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxflow import figures
from jaxflow.calibrate import calibrate, fit, load_campaign, load_dataset, report
from jaxflow.cli import main

ROOT = pathlib.Path(__file__).resolve().parents[1]
CONSTANT_NU = ROOT / "data" / "synthetic" / "constant_nu"  # slopes 19, 22, 24 deg

TINY_SET = """[dataset]
name = "tiny"
source = "attack test"
synthetic = true
[[interface]]
theta_deg = 22.0
file = "b.csv"
sigma = 1e-4
[[stopping_time]]
theta_deg = 22.0
value = 1.0
sigma = 0.1
"""
B_CSV = "t,b\n0.1,0.004\n0.2,0.0045\n"
# nz = 4 and one slope: the cheapest campaign that still runs L-BFGS steps
TINY_CAMPAIGN = """[campaign]
dataset = "ds"
nz = 4
[parameters]
delta_deg = { initial = 26.0, bounds = [25.0, 27.0] }
[fixed]
nu = 1e-3
[optimizer]
steps = 4
tolerance = 1e-15
"""


@pytest.fixture
def tiny(tmp_path):
    """A folder with the campaign c.toml and its data set ds/ (manifest.toml, b.csv)."""
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "manifest.toml").write_text(TINY_SET)
    (tmp_path / "ds" / "b.csv").write_text(B_CSV)
    (tmp_path / "c.toml").write_text(TINY_CAMPAIGN)
    return tmp_path


def cli(argv, folder):
    """(exit code, stderr lines) of main(argv) run in ``folder``."""
    err = io.StringIO()
    with contextlib.chdir(folder), contextlib.redirect_stderr(err), \
            contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(argv)
        except SystemExit as exit_:
            code = exit_.code
    return code, err.getvalue().rstrip("\n").split("\n")


def snapshot(folder):
    """{relative path: bytes or link target} of everything under ``folder``."""
    out = {}
    for p in sorted(pathlib.Path(folder).rglob("*")):
        key = str(p.relative_to(folder))
        if p.is_symlink():
            out[key] = ("link", os.readlink(p))
        elif p.is_file():
            out[key] = p.read_bytes()
        elif not p.is_dir():
            out[key] = ("node", stat.S_IFMT(p.lstat().st_mode))
    return out


def assert_one_error(code, lines, fragment, status=2):
    assert code == status, (code, lines)
    assert len(lines) == 1 and fragment in lines[0], lines
    assert "Traceback" not in lines[0]


@pytest.fixture
def no_work(monkeypatch):
    """Fail the test if a fit, a simulation or a benchmark starts: a refusal comes first."""
    def forbidden(*args, **kwargs):
        raise AssertionError("work started before the output paths were checked")
    import jaxflow.bench
    import jaxflow.calibrate
    monkeypatch.setattr(jaxflow.calibrate, "calibrate", forbidden)
    monkeypatch.setattr(jaxflow, "simulate", forbidden)
    monkeypatch.setattr(jaxflow.bench, "run", forbidden)


SIMULATE = ["simulate", "--nz", "4", "--t-end", "0.001", "--quiet"]


# ---- 2. outputs destroyed --------------------------------------------------------------------

@pytest.mark.parametrize("args, fragment", [
    (["--json", "out.png"], "--plot (default: next to --json) = 'out.png' is the same file as "
                            "--json 'out.png'"),
    (["--json", "X", "--plot", "X"], "--plot = 'X' is the same file as --json 'X'"),
    (["--json", "c.toml"], "--json = 'c.toml' is the same file as the campaign"),
    (["--json", "r.json", "--plot", "ds/b.csv"], "is the same file as the data set file"),
    (["--json", "ds/manifest.toml"], "is the same file as the data set file"),
    (["--json", "ds/../c.toml"], "is the same file as the campaign"),
    (["--json", "r.json", "--plot", "r.json.checkpoint.npz"], "same file as the checkpoint"),
    (["--json", "link.json"], "is the same file as the campaign"),  # link.json -> c.toml
    (["--json", "hard.csv"], "is the same file as the data set file"),  # a hard link to b.csv
])
def test_bad_path_calibrate_outputs_over_outputs_or_inputs(tiny, no_work, args, fragment):
    os.symlink("c.toml", tiny / "link.json")
    os.link(tiny / "ds" / "b.csv", tiny / "hard.csv")
    before = snapshot(tiny)
    code, lines = cli(["calibrate", "c.toml", *args, "--quiet"], tiny)
    assert_one_error(code, lines, fragment)
    assert snapshot(tiny) == before


@pytest.mark.parametrize("args, fragment", [
    (["--json", "X", "--plot", "X"], "--plot = 'X' is the same file as --json 'X'"),
    (["--json", "a/../X", "--plot", "X"], "is the same file as --json"),
    (["--json", "link", "--plot", "X"], "is the same file as --json 'link'"),  # link -> X
])
def test_bad_path_simulate_outputs_over_each_other(tmp_path, no_work, args, fragment):
    (tmp_path / "a").mkdir()
    os.symlink("X", tmp_path / "link")
    code, lines = cli([*SIMULATE, *args], tmp_path)
    assert_one_error(code, lines, fragment)
    assert sorted(os.listdir(tmp_path)) == ["a", "link"]


def test_bad_path_output_through_a_symlink_writes_its_target(tmp_path):
    (tmp_path / "real").mkdir()
    (tmp_path / "real" / "target.json").write_text("old\n")
    os.symlink("real/target.json", tmp_path / "link.json")
    code, lines = cli([*SIMULATE, "--json", "link.json"], tmp_path)
    assert code == 0, lines
    assert (tmp_path / "link.json").is_symlink()  # still a link, to the file now written
    assert os.readlink(tmp_path / "link.json") == "real/target.json"
    assert "t_stop" in json.loads((tmp_path / "real" / "target.json").read_text())
    assert sorted(os.listdir(tmp_path)) == ["link.json", "real"]
    assert os.listdir(tmp_path / "real") == ["target.json"]  # no staging file next to it


def special_files(folder):
    """A FIFO, and as root a private null device (never the real /dev/null: a failing test
    would replace it)."""
    os.mkfifo(folder / "fifo")
    made = ["fifo"]
    if os.geteuid() == 0:
        try:
            os.mknod(folder / "null", 0o666 | stat.S_IFCHR, os.makedev(1, 3))
            made.append("null")
        except OSError:
            pass
    return made


@pytest.mark.parametrize("command", [
    [*SIMULATE, "--json"], [*SIMULATE, "--plot"], ["calibrate", "c.toml", "--quiet", "--json"],
    ["calibrate", "c.toml", "--quiet", "--json", "r.json", "--plot"], ["bench", "--json"]])
def test_bad_path_devices_and_fifos_are_not_replaced(tiny, no_work, command):
    for name in special_files(tiny):
        code, lines = cli([*command, name], tiny)
        assert_one_error(code, lines, "not a regular file")
        mode = (tiny / name).lstat().st_mode
        assert stat.S_ISFIFO(mode) or stat.S_ISCHR(mode)
    assert not [p for p in os.listdir(tiny) if p.startswith(".jaxflow")]


def test_bad_path_the_real_dev_null_is_refused_before_any_write(no_work, tmp_path):
    # safe to run: /dev/null is refused by check_output before anything is staged in /dev
    code, lines = cli([*SIMULATE, "--json", "/dev/null"], tmp_path)
    assert_one_error(code, lines, "'/dev/null' is a device, not a regular file")
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)


@pytest.mark.parametrize("command", [
    [*SIMULATE, "--json", ""], [*SIMULATE, "--plot", ""], ["bench", "--json", ""],
    ["calibrate", "c.toml", "--json", ""], ["calibrate", "c.toml", "--plot", ""],
    ["figures", "--out", ""]])
def test_bad_path_an_empty_path_is_refused(tiny, no_work, command):
    before = snapshot(tiny)
    code, lines = cli(command, tiny)
    assert_one_error(code, lines, "is empty")
    assert snapshot(tiny) == before


# ---- 3. resume takes a checkpoint from another campaign --------------------------------------

class Killed(Exception):
    pass


def killed_at(step, sleep=0.0):
    """A log function that kills the fit after ``step`` (its checkpoint is written first when
    the kill comes with the next step's line)."""
    def log(message):
        if message.startswith("step    1/") and sleep:
            time.sleep(sleep)
        if message.startswith(f"step {step + 1:4d}/"):
            raise Killed
    return log


@pytest.fixture(scope="module")
def killed_run(tmp_path_factory):
    """A tiny campaign killed after step 2: (folder, campaign path, checkpoint path, bytes)."""
    folder = tmp_path_factory.mktemp("killed")
    (folder / "ds").mkdir()
    (folder / "ds" / "manifest.toml").write_text(TINY_SET)
    (folder / "ds" / "b.csv").write_text(B_CSV)
    (folder / "c.toml").write_text(TINY_CAMPAIGN)
    with pytest.raises(Killed):
        calibrate(load_campaign(folder / "c.toml"), json_path=folder / "r.json",
                  log=killed_at(2))
    checkpoint = folder / "r.json.checkpoint.npz"
    return folder, folder / "c.toml", checkpoint, checkpoint.read_bytes()


@pytest.fixture
def killed(killed_run, tmp_path):
    """A fresh copy of the killed run, to edit."""
    folder = tmp_path / "run"
    shutil.copytree(killed_run[0], folder)
    return folder


@pytest.mark.parametrize("edit, fragment", [
    (("c.toml", "[25.0, 27.0]", "[24.5, 27.5]"), "campaign file"),  # widened bounds
    (("ds/b.csv", "0.0045", "0.0046"), "data set file b.csv changed"),
    (("ds/manifest.toml", "sigma = 0.1", "sigma = 0.2"), "data set file manifest.toml changed"),
])
def test_kill_resume_refuses_a_checkpoint_of_another_campaign(killed, edit, fragment):
    name, old, new = edit
    path = killed / name
    path.write_text(path.read_text().replace(old, new))
    code, lines = cli(["calibrate", "c.toml", "--json", "r.json", "--resume", "--quiet"], killed)
    assert_one_error(code, lines, fragment)
    assert "belongs to another campaign" in lines[0] and "r.json.checkpoint.npz" in lines[0]
    assert (killed / "r.json.checkpoint.npz").exists() and not (killed / "r.json").exists()


def test_kill_resume_refuses_other_numerical_settings(killed):
    campaign = load_campaign(killed / "c.toml")
    with pytest.raises(ValueError, match="setting economical") as info:
        calibrate(campaign, json_path=killed / "r.json", resume=True, economical=False,
                  log=lambda m: None)
    assert len(str(info.value).splitlines()) == 1


def rewritten(original, change):
    """The checkpoint ``original`` (bytes) with its arrays changed by ``change(dict)``."""
    with np.load(io.BytesIO(original)) as data:
        arrays = {k: data[k] for k in data.files}
    change(arrays)
    out = io.BytesIO()
    np.savez(out, **arrays)
    return out.getvalue()


GARBAGE = {
    "truncated": lambda raw: raw[:len(raw) // 2],  # BadZipFile
    "empty": lambda raw: b"",
    "text": lambda raw: b"not a checkpoint\n",
    "npy": lambda raw: b"\x93NUMPY\x01\x00v\x00" + b" " * 118,
    "pickle": lambda raw: b"\x80\x04K\x01.",
    "foreign npz": lambda raw: rewritten(raw, lambda a: [a.clear(), a.update(w=np.ones(3))]),
    "no leaf": lambda raw: rewritten(raw, lambda a: a.pop("leaf3")),  # KeyError
    "leaf shape": lambda raw: rewritten(raw, lambda a: a.update(leaf1=np.ones((7, 7)))),
    "x shape": lambda raw: rewritten(raw, lambda a: a.update(x=np.ones(5))),
    "history": lambda raw: rewritten(raw, lambda a: a.update(history=np.array("[1, 2]"))),
    "history json": lambda raw: rewritten(raw, lambda a: a.update(history=np.array("{"))),
    "step": lambda raw: rewritten(raw, lambda a: a.update(step=np.array(10**6))),  # IndexError
    "step text": lambda raw: rewritten(raw, lambda a: a.update(step=np.array("two"))),
    "x nan": lambda raw: rewritten(raw, lambda a: a.update(x=np.array([np.nan]))),
    "folder": None,  # IsADirectoryError
}


@pytest.mark.parametrize("kind", sorted(GARBAGE))
def test_kill_resume_from_a_garbage_checkpoint_is_one_line(killed, kind):
    checkpoint = killed / "r.json.checkpoint.npz"
    if GARBAGE[kind] is None:
        checkpoint.unlink()
        checkpoint.mkdir()
    else:
        checkpoint.write_bytes(GARBAGE[kind](checkpoint.read_bytes()))
    campaign = load_campaign(killed / "c.toml")
    with pytest.raises(ValueError) as info:
        calibrate(campaign, json_path=killed / "r.json", resume=True, log=lambda m: None)
    message = str(info.value)
    assert type(info.value) is ValueError and len(message.splitlines()) == 1, message
    assert "r.json.checkpoint.npz" in message, message


def test_kill_garbage_checkpoint_on_the_command_line(killed):
    (killed / "r.json.checkpoint.npz").write_bytes(b"PK\x03\x04garbage")
    code, lines = cli(["calibrate", "c.toml", "--json", "r.json", "--resume", "--quiet"], killed)
    assert_one_error(code, lines, "r.json.checkpoint.npz: not a jaxflow checkpoint")


def test_kill_wall_time_covers_every_process_of_a_resumed_run(tiny):
    campaign = load_campaign(tiny / "c.toml")
    with pytest.raises(Killed):  # the first process: at least 1.5 s before its first checkpoint
        calibrate(campaign, json_path=tiny / "r.json", log=killed_at(2, sleep=1.5))
    start = time.perf_counter()
    record = calibrate(campaign, json_path=tiny / "r.json", resume=True, log=lambda m: None)
    second = time.perf_counter() - start
    assert [h["step"] for h in record["history"]] == [1, 2, 3, 4]
    assert record["wall_time_s"] >= second + 1.5


# ---- 4. NaN written as a result --------------------------------------------------------------

NU_NEXT_TO_ITS_BOUND = TINY_CAMPAIGN.replace(
    "delta_deg = { initial = 26.0, bounds = [25.0, 27.0] }",
    "nu = { initial = 1.0000000000000002e-05, bounds = [1e-5, 1e-4] }").replace(
    "nu = 1e-3", "delta_deg = 26.0").replace("steps = 4", "steps = 3")


def strict_json(path):
    def refuse(token):
        raise AssertionError(f"{path} holds {token}")
    return json.loads(pathlib.Path(path).read_text(), parse_constant=refuse)


def test_extreme_initial_value_next_to_a_bound_gives_a_finite_record(tiny):
    (tiny / "c.toml").write_text(NU_NEXT_TO_ITS_BOUND)
    code, lines = cli(["calibrate", "c.toml", "--json", "r.json", "--quiet"], tiny)
    if code == 2:  # refused: then with one line and no record
        assert len(lines) == 1 and not (tiny / "r.json").exists(), lines
        return
    assert code == 0, lines
    record = strict_json(tiny / "r.json")
    assert np.isfinite(record["parameters"]["nu"]) and 1e-5 <= record["parameters"]["nu"] <= 1e-4
    assert all(np.isfinite(h["misfit"]) for h in record["history"])


@pytest.mark.parametrize("table", ["interface", "stopping_time"])
def test_extreme_sigma_that_overflows_the_weights_is_refused_by_the_loader(tiny, table):
    text = TINY_SET.replace("sigma = 1e-4" if table == "interface" else "sigma = 0.1",
                            "sigma = 1e-300")
    (tiny / "ds" / "manifest.toml").write_text(text)
    with pytest.raises(ValueError, match=rf"sigma = 1e-300 in \[\[{table}\]\] is out of range"):
        load_dataset(tiny / "ds")


def test_extreme_profile_that_underflows_gives_an_honest_fit(tiny):
    # alpha1 = 1e-300: the layer is at rest at once, t_stop = 0 whatever delta. The fit used to
    # write NaN parameters and "converged: true"; then d t_stop / d delta was NaN and the fit
    # stopped with one line. With the stop's dense output the derivative is the true one, 0:
    # the fit ends, says the data do not constrain delta and gives no error bar, and writes no NaN
    (tiny / "c.toml").write_text(TINY_CAMPAIGN.replace("nu = 1e-3", "nu = 1e-3\nalpha1 = 1e-300"))
    (tiny / "ds" / "manifest.toml").write_text(  # the stopping time only
        TINY_SET.replace('[[interface]]\ntheta_deg = 22.0\nfile = "b.csv"\nsigma = 1e-4\n', ""))
    code, lines = cli(["calibrate", "c.toml", "--json", "r.json", "--quiet"], tiny)
    assert code == 0, lines
    assert any("do not constrain" in line and "delta_deg" in line for line in lines), lines
    assert all(line.startswith("jaxflow: warning: ") for line in lines), lines
    record = json.loads((tiny / "r.json").read_text())  # strict JSON: a NaN would not parse
    assert record["uncertainty"]["delta_deg"] is None  # no error bar on what is not determined
    assert record["parameters"]["delta_deg"] == 26.0  # the start: nothing pulls delta anywhere


def test_extreme_nan_in_a_fit_stops_it_at_that_step(tiny, monkeypatch):
    # a misfit that turns NaN in the steps (as the sigmoid at x = -inf did): one line naming
    # the step, and no record
    from jaxflow.calibrate import model
    objective = model.Misfit.objective

    def poisoned(self, x):  # NaN for the steps; the initial misfit is computed apart
        return objective(self, x) * jnp.nan
    monkeypatch.setattr(model.Misfit, "objective", poisoned)
    with pytest.raises(ValueError, match=r"c.toml: step 1: the misfit is not finite") as info:
        calibrate(load_campaign(tiny / "c.toml"), json_path=tiny / "r.json", log=lambda m: None)
    assert len(str(info.value).splitlines()) == 1
    assert not (tiny / "r.json").exists()


def test_extreme_records_are_written_without_nan(tmp_path):
    with pytest.raises(ValueError):
        fit.write_json(tmp_path / "r.json", {"misfit": float("nan")})
    assert os.listdir(tmp_path) == []


# ---- 8. tracebacks instead of errors ---------------------------------------------------------

def enospc(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


@pytest.mark.parametrize("target", ["json", "plot"])
def test_disk_full_in_simulate_is_one_line(tmp_path, monkeypatch, target):
    if target == "json":
        import jaxflow.cli
        monkeypatch.setattr(jaxflow.cli, "_dump_json", enospc)
    else:
        import jaxflow.plotting
        monkeypatch.setattr(jaxflow.plotting, "plot_solution", enospc)
    code, lines = cli([*SIMULATE, "--json", "r.json", "--plot", "r.png"], tmp_path)
    assert_one_error(code, lines, "No space left on device")
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("target", ["checkpoint", "record", "plot"])
def test_disk_full_in_calibrate_is_one_line(tiny, monkeypatch, target):
    before = snapshot(tiny)
    if target == "checkpoint":
        monkeypatch.setattr(np, "savez", enospc)
    elif target == "record":
        monkeypatch.setattr(json, "dump", enospc)
    else:
        monkeypatch.setattr(report, "plot_fit", enospc)
    code, lines = cli(["calibrate", "c.toml", "--json", "r.json", "--quiet"], tiny)
    assert_one_error(code, lines, "No space left on device")
    left = set(snapshot(tiny)) - set(before)
    assert not [f for f in left if ".jaxflow-" in f], left
    if target == "plot":  # the record is whole; the message says how to redraw the plot
        assert left == {"r.json"} and "--plot-only" in lines[0]
    elif target == "record":
        assert left == {"r.json.checkpoint.npz"}  # the last step is kept for --resume
    else:
        assert left == set()


def test_disk_full_in_figures_is_one_line(tmp_path, monkeypatch):
    monkeypatch.setattr(figures, "ALL", {"stub": enospc})
    code, lines = cli(["figures", "--out", "figs", "--quiet"], tmp_path)
    assert_one_error(code, lines, "No space left on device")
    assert os.listdir(tmp_path) == []


@contextlib.contextmanager
def full_tmpfs(folder, size="24k"):
    """A small tmpfs mounted on ``folder`` (root with CAP_SYS_ADMIN only, else skip)."""
    folder.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root")
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)],
                          capture_output=True)
    if made.returncode:
        pytest.skip(f"cannot mount a tmpfs: {made.stderr.decode().strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", str(folder)], check=True)


def test_disk_full_on_a_real_full_file_system(tmp_path):
    with full_tmpfs(tmp_path / "mnt") as mnt:
        (mnt / "ballast").write_bytes(b"x" * 16_000)  # leave about 8 kB: the JSON needs more
        code, lines = cli(["simulate", "--nz", "50", "--quiet", "--json", "mnt/r.json",
                           "--plot", "mnt/r.png"], tmp_path)
        assert_one_error(code, lines, "No space left on device")
        assert os.listdir(mnt) == ["ballast"]


def test_extreme_thin_layer_is_one_line_not_a_zero_division(tmp_path):
    # --h 1e-300: dZ^2 underflowed to 0 and the CFL step of the planner (timegrid.plan) divided
    # by it; the scene now refuses a thickness outside [1 nm, 1 km]
    code, lines = cli(["simulate", "--h", "1e-300", "--b0", "0", "--quiet"], tmp_path)
    assert_one_error(code, lines, "h = 1e-300 is out of range")
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("args", [["--courant", "1e-300"], ["--t-end", "1e300"],
                                  ["--h", "1e300", "--b0", "0"], ["--nu", "1e300"],
                                  ["--h", "1e-300", "--b0", "0", "--rheology", "inviscid"]])
def test_extreme_planner_inputs_give_one_short_line(tmp_path, args):
    # a step count of 1.4e304 was printed with its 305 digits; dZ^2 overflowing (h = 1e300) or
    # a step count of inf (nu = 1e300) raised OverflowError from timegrid.plan
    code, lines = cli(["simulate", "--quiet", *args], tmp_path)
    assert code == 2 and len(lines) == 1 and len(lines[0]) < 300, lines
    assert not any(len(w) > 15 and w.isdigit() for w in lines[0].split()), lines


def test_kill_ctrl_c_in_calibrate_keeps_the_checkpoint(tiny, monkeypatch):
    save = fit._save_checkpoint

    def save_then_interrupt(path, x, state, step, *rest):
        save(path, x, state, step, *rest)
        if step == 2:
            raise KeyboardInterrupt
    monkeypatch.setattr(fit, "_save_checkpoint", save_then_interrupt)
    code, lines = cli(["calibrate", "c.toml", "--json", "r.json", "--quiet"], tiny)
    assert_one_error(code, lines, "interrupted; r.json.checkpoint.npz keeps the last finished "
                                  "step: continue with --resume", status=130)
    assert (tiny / "r.json.checkpoint.npz").exists() and not (tiny / "r.json").exists()


def test_kill_a_real_sigint_exits_130_with_one_line(tiny, record_property):
    # The command runs as from an interactive shell, with Python's own Ctrl-C handler: a process
    # started in the background of a non-interactive shell (as `bash .ci/run &` is) inherits
    # SIGINT ignored, and Python then leaves it ignored, so that every SIGINT was lost (the run
    # went on to step 4 and exited 0, measured). Should one still be lost, a user would press
    # Ctrl-C again: the test sends SIGINT again whenever a further step line shows the previous
    # one was lost (at most three in all, recorded), and asserts what the command does with the
    # one it receives.
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    sent = 0
    command = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
               "from jaxflow.cli import main; sys.exit(main())")
    with subprocess.Popen([sys.executable, "-c", command, "calibrate", "c.toml", "--json",
                           "r.json"], cwd=tiny, env=env, stderr=subprocess.PIPE,
                          text=True) as proc:
        rest = []
        for line in proc.stderr:  # interrupt once the first step is checkpointed
            rest.append(line)
            if line.startswith("step    2/") or (sent and line.startswith("step ") and sent < 3):
                proc.send_signal(signal.SIGINT)
                sent += 1
                rest = []
        rest = "".join(rest)
        code = proc.wait(timeout=120)
    record_property("sigints_sent", sent)
    assert code == 130, rest
    tail = rest.strip().splitlines()
    assert "Traceback" not in rest and len(tail) <= 2 and "interrupted" in tail[-1], rest
    assert (tiny / "r.json.checkpoint.npz").exists() and not (tiny / "r.json").exists()


# ---- 10. planning errors name the campaign file and line -------------------------------------

PLANNED = """[campaign]
dataset = "{dataset}"
rheology = "constant"
nz = 20
courant = 0.9
[parameters]
nu = {{ initial = 3e-5, bounds = [1e-5, 1e-4] }}
delta_deg = {{ initial = 26.5, bounds = [25.5, 28.0] }}
[optimizer]
steps = 4
"""


EXPONENTIAL_AT_9 = """[campaign]
dataset = "ds"
nz = 20
[parameters]
delta_deg = { initial = 26.0, bounds = [25.0, 27.0] }
[fixed]
nu = 1e-3
h = 9
initial_profile = "exponential"
"""


@pytest.mark.parametrize("edit, key", [
    (("nz = 20", "nz = 100000"), "nz ="),
    (("courant = 0.9", "courant = 1e-300"), "courant ="),
    (("[25.5, 28.0]", "[24.0001, 28.0]"), "delta_deg ="),  # steepest slope 24 deg
    (("nz = 20", "nz = 200"), "dataset ="),  # with a data time of 500 s
    (None, "h ="),  # an exponential profile that overflows at h = 9
])
def test_bad_campaign_planning_errors_name_file_and_line(tiny, edit, key):
    if key == "h =":
        text = EXPONENTIAL_AT_9
    else:
        text = PLANNED.format(dataset=CONSTANT_NU).replace(*edit)
    if key == "dataset =":
        (tiny / "ds" / "b.csv").write_text("t,b\n0.1,0.004\n500,0.005\n")
        text = text.replace(str(CONSTANT_NU), "ds")
    path = tiny / "c.toml"
    path.write_text(text)
    with pytest.raises(ValueError) as info:
        load_campaign(path)
    message = str(info.value)
    line = next(i for i, t in enumerate(text.split("\n"), start=1) if t.startswith(key))
    assert message.startswith(f"{path}:{line}: theta = "), message
    assert len(message) < 420 and len(message.splitlines()) == 1, message
    assert "t_end" not in message and not any(len(w) > 12 and w.isdigit()
                                              for w in message.replace(",", " ").split())


def test_bad_campaign_planning_error_on_the_command_line(tiny):
    (tiny / "c.toml").write_text(PLANNED.format(dataset=CONSTANT_NU)
                                 .replace("courant = 0.9", "courant = 1e-300"))
    code, lines = cli(["calibrate", "c.toml", "--json", "r.json", "--quiet"], tiny)
    assert_one_error(code, lines, "c.toml:5: theta = 19 deg: ")
    assert "raise courant" in lines[0] and len(lines[0]) < 400


# ---- 11. the L-BFGS step compiles once --------------------------------------------------------

def test_extreme_lbfgs_step_is_traced_once_over_three_steps(tiny):
    traced = []

    def listen(event, duration, **kwargs):
        if event == "/jax/core/compile/jaxpr_trace_duration" and kwargs.get("fun_name") == "step":
            traced.append(duration)
    (tiny / "c.toml").write_text(TINY_CAMPAIGN.replace("steps = 4", "steps = 3"))
    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        record = calibrate(load_campaign(tiny / "c.toml"), log=lambda m: None)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert record["steps"] == 3
    assert len(traced) == 1, f"the step was traced {len(traced)} times"


# ---- 12. smaller -----------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["../../../../../../etc/passwd", "/etc/passwd", "out.csv"])
def test_bad_data_a_file_outside_the_data_set_is_refused(tiny, name):
    if name == "out.csv":  # a symlink inside the folder to a file outside it
        (tiny / "secret.csv").write_text("t,b\nsecret line that must not be echoed\n")
        os.symlink(tiny / "secret.csv", tiny / "ds" / "out.csv")
    (tiny / "ds" / "manifest.toml").write_text(TINY_SET.replace("b.csv", name))
    with pytest.raises(ValueError) as info:
        load_dataset(tiny / "ds")
    message = str(info.value)
    assert "leads outside the data set folder" in message, message
    assert "root:" not in message and "secret" not in message


def test_bad_data_a_header_is_quoted_as_a_short_excerpt(tiny):
    secret = "TOP-SECRET-" + "x" * 100
    (tiny / "ds" / "b.csv").write_text(secret + "\n")
    with pytest.raises(ValueError, match="header must be 't,b'") as info:
        load_dataset(tiny / "ds")
    assert secret[:40] not in str(info.value)


def test_kill_while_plotting_then_plot_only_redraws(tiny):
    record = {"parameters": {"delta_deg": 26.0}, "initial": {"parameters": {"delta_deg": 26.5}},
              "misfit": 1.0, "steps": 0}
    (tiny / "r.json").write_text(json.dumps(record))
    code, lines = cli(["calibrate", "c.toml", "--json", "r.json", "--plot-only", "--quiet"], tiny)
    assert code == 0, lines
    assert (tiny / "r.png").read_bytes()[:4] == b"\x89PNG"
    assert json.loads((tiny / "r.json").read_text()) == record  # the record is only read


@pytest.mark.parametrize("contents, fragment", [
    (None, "no record; run the fit first"),
    ("{", "not a fit record"),
    ('{"parameters": {"nu": 1.0}, "initial": {"parameters": {"nu": 1.0}}, "misfit": 1}',
     "not a fit record of this campaign"),
])
def test_bad_path_plot_only_without_a_usable_record(tiny, no_work, contents, fragment):
    if contents is not None:
        (tiny / "r.json").write_text(contents)
    code, lines = cli(["calibrate", "c.toml", "--json", "r.json", "--plot-only", "--quiet"], tiny)
    assert_one_error(code, lines, fragment)
    assert not (tiny / "r.png").exists()


def dead_pid():
    pid = 999_999
    while True:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return pid
        except OSError:
            pass
        pid -= 1


def test_kill_stale_staging_files_of_dead_processes_are_removed(tmp_path):
    stale = tmp_path / f".jaxflow-{dead_pid()}-abc.tmp"
    alive = tmp_path / f".jaxflow-{os.getppid()}-def.tmp"  # a running process's: kept
    stale.write_text("half a record")
    alive.write_text("being written")
    code, lines = cli([*SIMULATE, "--json", "r.json"], tmp_path)
    assert code == 0, lines
    assert sorted(os.listdir(tmp_path)) == sorted([alive.name, "r.json"])


def test_bad_campaign_fixed_h_below_the_data_is_refused(tiny):
    (tiny / "c.toml").write_text(TINY_CAMPAIGN.replace("nu = 1e-3", "nu = 1e-3\nh = 0.0042\n"
                                                                    "b0 = 0.001"))
    with pytest.raises(ValueError, match=r"c.toml:\d+: h = 0.0042 m in \[fixed\] is below the "
                                         r"data: b.csv has b = 0.0045 m"):
        load_campaign(tiny / "c.toml")


@pytest.mark.parametrize("rheology, key, free", [
    ("mu-i", "nu = 1e-3", "mu2_deg = { initial = 30.0, bounds = [28.0, 31.0] }"),
    ("constant", "mu2_deg = 29.0", None), ("constant", "I0 = 0.3", None)])
def test_bad_campaign_fixed_parameter_of_another_rheology(tiny, rheology, key, free):
    text = TINY_CAMPAIGN.replace("[campaign]", f'[campaign]\nrheology = "{rheology}"')
    if free:
        text = text.replace("[parameters]", f"[parameters]\n{free}")
    else:
        text = text.replace("nu = 1e-3", f"nu = 1e-3\n{key}")
    (tiny / "c.toml").write_text(text)
    name = key.split()[0]
    with pytest.raises(ValueError, match=rf"{name} in \[fixed\] does not apply to rheology "
                                         f"{rheology}"):
        load_campaign(tiny / "c.toml")
