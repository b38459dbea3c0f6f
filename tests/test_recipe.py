"""The swing-up recipe as a user runs it: outputs, strict resume, exact logs after a kill, every bad input refused,
a folder that moves, one process per folder, signals that say so, a full disk."""
import errno
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import faults  # tests/faults.py

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "pendulum_swingup.py"
FAULTS = ROOT / "tests" / "faults.py"  # runs the recipe with a fault patched in from outside
QUICK = ["--set", "epochs=2", "train_trials=3", "trials_per_update=2", "--no-gif", "--no-figures"]


from ctrnn_torchrl.recipes import pendulum_swingup as recipe  # noqa: E402  (RECIPE runs its main)


def _env(env=None) -> dict:
    # this checkout's package, not whichever one the interpreter has installed (another worktree's)
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": path, **(env or {})}


def run(out, *args, env=None, check=True, fault=None):
    launch = [str(FAULTS), fault, str(RECIPE)] if fault else [str(RECIPE)]
    cmd = [sys.executable, *launch, "--out", str(out), "--checkpoint-every", "0", *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=_env(env))
    if check and proc.returncode:
        raise AssertionError(f"{cmd} exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    return proc


def start(out, *args, stderr: Path) -> subprocess.Popen:
    """The recipe in a process of its own, left running; its stderr (the progress bar too) into the file ``stderr``."""
    cmd = [sys.executable, str(RECIPE), "--out", str(out), *args]
    with open(stderr, "w") as err:
        return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, text=True, env=_env())


def wait_for(path: Path, proc: subprocess.Popen, timeout: float = 300.0) -> None:
    """Until ``path`` exists (the running recipe got that far)."""
    deadline = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None:
            raise AssertionError(f"the recipe ended ({proc.returncode}) before {path}")
        if time.monotonic() > deadline:
            raise AssertionError(f"no {path} after {timeout} s")
        time.sleep(0.1)


def main(out, *args) -> int:
    """The recipe in this process (quicker than a new interpreter)."""
    return recipe.main(["--out", str(out), "--checkpoint-every", "0", *args])


def last_line(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err, err[-3000:]
    return err.strip().splitlines()[-1]


def snapshot(folder: Path) -> dict:
    """Every file's bytes (the checkpoint's too): to show that a refused command changed nothing."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def logs(folder: Path) -> dict:
    """Every CSV log but the wall times (``seconds_*``: no two runs share them)."""
    return {str(p.relative_to(folder)): p.read_text() for p in sorted((folder / "logs").rglob("*.csv"))
            if not p.name.startswith("seconds_")}


def test_recipe_writes_each_learners_outputs_and_a_policy_that_loads(tmp_path):
    from ctrnn_torchrl import load_policy
    from ctrnn_torchrl.envs import make_swingup_env

    out = tmp_path / "run"
    run(out, "--seeds", "0-1", "--max-trials", "6", "--set", "epochs=2", "trials_per_update=3", "--no-gif")
    for name in ("seed0", "seed1"):
        m = json.loads((out / name / "metrics.json").read_text())
        assert m["trials_total"] == len(m["returns"]) == len(m["stored"]) == 6
        assert len(m["eval_returns"]) == len(m["eval_balanced"]) == 2  # one noise-free trial per update
        for key in ("learned_balance_trial", "learned_balance_wall_s", "kept_balance", "robust_balance", "eval_return"):
            assert key in m
        assert m["robust_balance"] in (True, False)
        assert 0.0 <= m["speed_r2"]["theta"] <= m["speed_r2"]["theta_context"] <= 1.0
        for png in ("learning_curve", "phase_portraits", "time_course", "context_vs_speed"):
            assert (out / name / f"{png}.png").stat().st_size > 1000
        for policy_file in ("policy.pt", "final_policy.pt"):
            policy = load_policy(out / name / policy_file)
            env = make_swingup_env(max_steps=400)
            env.append_transform(policy[0].make_tensordict_primer())
            assert env.rollout(400, policy)["next", "reward"].shape == (400, 1)
    summary = (out / "summary.md").read_text()
    assert "Learned balance: " in summary and "| seed0 |" in summary


def _kill_and_resume(tmp_path, fault):
    args = ["--seeds", "0-2", "--max-trials", "10", *QUICK]
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    run(whole, *args)
    proc = run(killed, *args, fault=fault, check=False)
    assert proc.returncode == -9, proc.stderr[-2000:]  # SIGKILL at the fault
    assert not (killed / "summary.md").exists()
    resumed = run(killed, *args)
    assert "resuming" in resumed.stderr
    for name in ("seed0", "seed1", "seed2"):
        a = json.loads((whole / name / "metrics.json").read_text())
        b = json.loads((killed / name / "metrics.json").read_text())
        for key in ("returns", "stored", "eval_returns", "learned_balance_trial", "best_return"):
            assert a[key] == b[key], key
    assert logs(whole) == logs(killed)  # every update in every learner's log exactly once
    steps = [line.split(",")[0] for line in (killed / "logs" / "seed0" / "scalars" / "return.csv").read_text().split()]
    assert steps == ["2", "4", "6", "8", "10"]


def test_a_run_killed_after_a_checkpoint_resumes_to_the_same_results_and_logs(tmp_path):
    _kill_and_resume(tmp_path, "kill-after-save:2")


def test_a_run_killed_between_two_learners_log_rows_resumes_with_each_row_once(tmp_path):
    # after the checkpoint of update 2 (trial 4), seed0's rows of update 3 (trial 6) written, seed1's and seed2's not
    _kill_and_resume(tmp_path, "kill-at-log:seed1:6")


def test_a_fresh_run_over_old_logs_starts_them_anew(tmp_path):
    out = tmp_path / "run"
    run(out, "--seeds", "0", "--max-trials", "4", *QUICK)
    (out / "checkpoint.pt").unlink()  # a bad checkpoint removed: the run starts again
    run(out, "--seeds", "0", "--max-trials", "4", *QUICK)
    steps = [line.split(",")[0] for line in (out / "logs" / "seed0" / "scalars" / "return.csv").read_text().split()]
    assert steps == ["2", "4"]


@pytest.fixture(scope="module")
def finished_two_seeds(tmp_path_factory) -> Path:
    """One finished run of seeds 0-1 over 4 trials, made once for the tests that copy it."""
    out = tmp_path_factory.mktemp("finished") / "run"
    run(out, "--seeds", "0-1", "--max-trials", "4", *QUICK)
    return out


@pytest.mark.parametrize("changed", [
    ["--set", "epochs=2", "train_trials=3", "trials_per_update=2", "phi=20"],
    ["--set", "epochs=1", "train_trials=3", "trials_per_update=2"],
    ["--set", "epochs=2", "train_trials=3", "trials_per_update=4"],
    ["--set", "epochs=2", "train_trials=3", "trials_per_update=2", "--sweep", "phi=20.0"],
    ["--set", "epochs=2", "train_trials=3", "trials_per_update=2", "--no-context"],
    ["--set", "epochs=2", "train_trials=3", "trials_per_update=2", "--full-observation"],
    ["--set", "epochs=2", "train_trials=3", "trials_per_update=2", "--preset", "paper"],
])
def test_resuming_with_other_settings_is_refused_before_anything_changes(tmp_path, capsys, finished_two_seeds, changed):
    out = tmp_path / "run"
    shutil.copytree(finished_two_seeds, out)  # a copied run folder is the same run (a test below)
    before = snapshot(out)
    threads = torch.get_num_threads()
    try:  # in this process: the refusal comes before any training, so no subprocess's imports are needed
        code = recipe.main(["--out", str(out), "--seeds", "0-1", "--max-trials", "8", "--no-gif", "--no-figures",
                            *changed])
    except SystemExit as exit_:
        code = exit_.code
    finally:
        torch.set_num_threads(threads)
    assert code == 2
    message = capsys.readouterr().err.strip().splitlines()[-1]
    assert "checkpoint" in message and "command" in message and "--out" in message
    assert snapshot(out) == before


def test_resume_names_each_differing_field_with_both_values(tmp_path):
    from ctrnn_torchrl.learners import LearnerConfig, RunMismatch, SwingUpRun

    config = LearnerConfig(epochs=1, trials_per_update=2)
    first = SwingUpRun(tmp_path, [0], config, progress=False, write_figures=False)
    first.open()
    first.run(2)
    first.close()  # its folder's lock released (finish() would too)
    with pytest.raises(RunMismatch, match=r"phi: checkpoint 50\.0, command 20\.0; sigma_end: checkpoint 0\.05, "
                                          r"command 0\.1"):
        SwingUpRun(tmp_path, [0], config.replace(phi=20.0, sigma_end=0.1), progress=False).check_resumable()
    with pytest.raises(RunMismatch, match=r"seeds: checkpoint \[0\], command \[1\]"):
        SwingUpRun(tmp_path, [1], config, names=["seed0"], progress=False).check_resumable()
    # only the budget may change: a longer run of the same settings resumes
    more = SwingUpRun(tmp_path, [0], config, progress=False, write_figures=False)
    more.open()
    assert more.trial == 2
    more.run(4)
    assert more.trial == 4


@pytest.mark.parametrize("content", [b"", os.urandom(256), "other torch file"])
def test_an_unreadable_checkpoint_is_refused_naming_the_file(tmp_path, content):
    out = tmp_path / "run"
    out.mkdir()
    ckpt = out / "checkpoint.pt"
    if content == "other torch file":
        torch.save({"weights": torch.zeros(3)}, ckpt)
    else:
        ckpt.write_bytes(content)
    before = snapshot(out)
    proc = run(out, "--seeds", "0", "--max-trials", "4", *QUICK, check=False)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert str(ckpt) in lines[-1] and "aside" in lines[-1]
    assert not any("Traceback" in line for line in lines)
    assert snapshot(out) == before


@pytest.mark.parametrize("argv, flag", [
    (["--set", "sigma_start=-1"], "sigma_start"),
    (["--set", "phi=1e400"], "phi"),
    (["--set", "sigma_end=nan"], "sigma_end"),
    (["--set", "phi=abc"], "phi"),
    (["--set", "epochs=2.5"], "epochs"),
    (["--set", "train_on=worst"], "train_on"),
    (["--set", "nonsense=1"], "nonsense"),
    (["--set", "phi"], "NAME=VALUE"),
    (["--sweep", "phi="], "--sweep phi="),
    (["--sweep", "phi=10,-1"], "phi"),
    (["--sweep", "lr=0.1,0.2"], "may differ"),
    (["--seeds", "a-b"], "--seeds a-b"),
    (["--seeds", "3-1"], "--seeds 3-1"),
    (["--seeds", "0,0"], "twice"),
    (["--max-trials", "0"], "--max-trials"),
    (["--max-trials", "1"], "--max-trials 1: less than one update, which runs trials_per_update=8"),
    (["--max-trials", "3", "--set", "trials_per_update=4"], "at least 4"),
    (["--set", "keep_robust=True", "keep_balance=False"], "keep_robust"),
    (["--preset", "population", "--seeds", "0-2", "--sweep", "phi=20,50"], "two settings in one population"),
])
def test_bad_input_is_an_argparse_error_before_any_folder_is_made(tmp_path, capsys, argv, flag):
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as exit_info:
        recipe.build(["--out", str(out), *argv])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert flag in err and "Traceback" not in err
    assert not out.exists()


def test_recipe_parsers():
    from ctrnn_torchrl.learners import cli

    assert cli.parse_seeds("0-2,5") == [0, 1, 2, 5]
    assert cli._values("20,50") == [20, 50]
    assert cli._values("[5,1,1,5,5,5],5.0") == [[5, 1, 1, 5, 5, 5], 5.0]
    assert cli._values("best,recent") == ["best", "recent"]
    assert cli._label([5, 1, 1]) == "5-1-1"
    _, run_ = recipe.build(["--seeds", "0-1", "--sweep", "phi=20,50", "--out", "x"])
    assert run_.names == ["seed0_phi20.0", "seed1_phi20.0", "seed0_phi50.0", "seed1_phi50.0"]


# ---------------------------------------------------------------------------------------------- issue 24's defects
def steps_of(folder: Path, name: str = "seed0") -> list[str]:
    return [line.split(",")[0] for line in (folder / "logs" / name / "scalars" / "return.csv").read_text().split()]


def test_a_copied_run_folder_resumes_into_itself_and_leaves_the_original_alone(tmp_path):
    """1. The checkpoint held the logs' absolute path: a copy resumed with more trials appended to the original's logs."""
    args = ["--seeds", "0-1", *QUICK]
    original, copy = tmp_path / "original", tmp_path / "copy"
    assert main(original, *args, "--max-trials", "4") == 0
    shutil.copytree(original, copy)
    before = snapshot(original)
    assert main(copy, *args, "--max-trials", "8") == 0
    assert snapshot(original) == before
    assert steps_of(copy) == ["2", "4", "6", "8"]
    assert json.loads((copy / "seed0" / "metrics.json").read_text())["trials_total"] == 8
    assert main(original, *args, "--max-trials", "8") == 0  # and the original resumes into itself: the same run
    assert logs(original) == logs(copy)


def test_a_resume_with_another_logger_is_refused_and_no_log_row_is_lost(tmp_path, capsys):
    """2. Another --logger was accepted on a resume, and switching back to csv rewrote the CSV logs empty."""
    pytest.importorskip("tensorboard")
    out, args = tmp_path / "run", ["--seeds", "0-1", *QUICK]
    assert main(out, *args, "--max-trials", "4") == 0
    before = snapshot(out)
    capsys.readouterr()
    assert main(out, *args, "--max-trials", "8", "--logger", "tensorboard") == 2
    line = last_line(capsys)
    assert "logger: checkpoint 'csv', command 'tensorboard'" in line and "--out" in line
    assert snapshot(out) == before
    assert main(out, *args, "--max-trials", "8") == 0  # the csv run goes on, every row in its logs
    for name in ("seed0", "seed1"):
        for path in (out / "logs" / name / "scalars").glob("*.csv"):
            assert [row.split(",")[0] for row in path.read_text().split()] == ["2", "4", "6", "8"], path


def test_a_second_process_on_one_out_is_refused_naming_the_first_ones_pid(tmp_path, capsys):
    """3. Two processes on one --out both ran, every log row written twice. A SIGKILL leaves no stale lock."""
    out, args = tmp_path / "run", ["--seeds", "0-1", *QUICK]
    first = start(out, *args, "--max-trials", "100000", "--checkpoint-every", "0", stderr=tmp_path / "first.err")
    try:
        wait_for(out / "checkpoint.pt", first)
        capsys.readouterr()
        assert main(out, *args, "--max-trials", "4") == 2
        line = last_line(capsys)
        assert f"pid {first.pid}" in line and str(out / "run.lock") in line and "--out" in line
        assert first.poll() is None  # the first one runs on
    finally:
        first.kill()
        first.wait()
    assert main(out, *args, "--max-trials", "4") == 0  # its lock went with it


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_stops_the_run_with_a_checkpoint_a_line_saying_where_and_no_outputs(tmp_path, sig):
    """4. Ctrl-C exited 0 and wrote every final output, as if the run had finished."""
    out = tmp_path / "run"
    log = tmp_path / "stderr.txt"
    proc = start(out, "--seeds", "0-1", *QUICK, "--max-trials", "100000", "--checkpoint-every", "600", stderr=log)
    try:
        wait_for(out / "logs" / "seed0" / "scalars" / "return.csv", proc)  # an update done, no checkpoint due yet
        proc.send_signal(sig)
        proc.wait(timeout=120)
    finally:
        proc.kill()
    err = log.read_text()
    assert proc.returncode == 128 + sig, err[-3000:]
    assert "Traceback" not in err
    line = err.strip().splitlines()[-1]
    match = re.search(rf"stopped by {signal.Signals(sig).name} at trial (\d+) of 100000 .* resume with (.*)$", line)
    assert match, line
    trial = int(match.group(1))
    assert torch.load(out / "checkpoint.pt", weights_only=False)["learners"]["trial"] == trial  # saved at the stop
    written = {p.name for p in out.rglob("*")}
    assert not written & {"summary.md", "metrics.json", "policy.pt", "final_policy.pt"}, written
    command = shlex.split(match.group(2))  # the command printed resumes the run (here to the trial it reached)
    assert command[0] == "python" and Path(command[1]).resolve() == RECIPE
    argv = command[2:]
    argv[argv.index("--max-trials") + 1] = str(trial)
    assert recipe.main(argv) == 0
    assert json.loads((out / "seed0" / "metrics.json").read_text())["trials_total"] == trial


def test_an_out_that_is_a_file_is_an_argparse_error_before_anything_is_built(tmp_path, capsys, monkeypatch):
    """5. --out naming an existing file: a FileExistsError traceback, after the learners were built."""
    from ctrnn_torchrl.learners import run as run_module

    monkeypatch.setattr(run_module, "BatchedLearners", lambda *a, **k: pytest.fail("learners built"))
    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    for out in (notes, notes / "run"):
        with pytest.raises(SystemExit) as exit_info:
            recipe.main(["--out", str(out), *QUICK])
        assert exit_info.value.code == 2
        line = last_line(capsys)
        assert f"--out {out}" in line and f"{notes} exists and is not a folder" in line
    assert notes.read_text() == "mine" and sorted(tmp_path.iterdir()) == [notes]


def test_an_out_on_a_read_only_file_system_is_an_argparse_error(tmp_path, capsys, monkeypatch):
    """5. --out on a read-only file system: an OSError [Errno 30] traceback.

    There is no read-only mount to test on: os.statvfs reports one under ``ro`` and os.mkdir there
    fails with EROFS, as they do on a real one.
    """
    ro = tmp_path / "ro"
    ro.mkdir()
    real_statvfs, real_mkdir = os.statvfs, os.mkdir

    def under(path) -> bool:
        path = Path(path).absolute()
        return path == ro or ro in path.parents

    def statvfs(path):
        st = real_statvfs(path)
        flag = st.f_flag | os.ST_RDONLY if under(path) else st.f_flag
        return os.statvfs_result((st.f_bsize, st.f_frsize, st.f_blocks, st.f_bfree, st.f_bavail, st.f_files,
                                  st.f_ffree, st.f_favail, flag, st.f_namemax))

    def mkdir(path, *args, **kwargs):
        if under(path):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))
        return real_mkdir(path, *args, **kwargs)

    monkeypatch.setattr(os, "statvfs", statvfs)
    monkeypatch.setattr(os, "mkdir", mkdir)
    with pytest.raises(SystemExit) as exit_info:
        recipe.main(["--out", str(ro / "run"), *QUICK, "--max-trials", "2"])
    assert exit_info.value.code == 2
    line = last_line(capsys)
    assert f"--out {ro / 'run'}" in line and f"{ro} is on a read-only file system" in line
    assert list(ro.iterdir()) == []


def test_a_full_disk_at_a_checkpoint_is_one_line_exit_1_the_old_checkpoint_intact_and_no_tmp(tmp_path, capsys,
                                                                                              monkeypatch):
    """5. A full disk during a checkpoint: torch.save's RuntimeError traceback and a checkpoint.pt.tmp left."""
    out, args = tmp_path / "run", ["--seeds", "0-1", *QUICK, "--max-trials", "8"]
    faults.install("enospc-at-save:2", monkeypatch.setattr)  # the second checkpoint (trial 4) hits a full disk
    assert main(out, *args) == 1
    line = last_line(capsys)
    assert f"{out / 'checkpoint.pt'}: cannot write the checkpoint (No space left on device" in line
    assert "previous one is left as it was" in line and "same command" in line
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]
    assert torch.load(out / "checkpoint.pt", weights_only=False)["learners"]["trial"] == 2
    monkeypatch.undo()  # space again: the same command resumes from it
    assert main(out, *args) == 0
    assert steps_of(out) == ["2", "4", "6", "8"]


def test_max_trials_not_a_whole_number_of_updates_says_how_many_run(tmp_path, capsys):
    """6. --max-trials 1 silently ran a whole update of 8 trials (below one update: the bad-input test above)."""
    recipe.build(["--out", str(tmp_path / "never"), "--max-trials", "12"])  # the default preset: 8 trials an update
    assert "--max-trials 12 is not a whole number of updates of 8 trials: each learner runs 16" in capsys.readouterr().err
    assert not (tmp_path / "never").exists()


def test_a_signal_while_the_outputs_are_written_stops_before_summary_md(tmp_path, capsys, monkeypatch):
    """4. The run is whole by then: the learners' outputs stop after the one under way, summary.md (last) is not written."""
    from ctrnn_torchrl.learners import run as run_module

    real = run_module.write_learner_outputs

    def write_then_signal(record, *args, **kwargs):
        out = real(record, *args, **kwargs)
        os.kill(os.getpid(), signal.SIGTERM)  # to this process: the recipe's finish() takes it
        return out

    monkeypatch.setattr(run_module, "write_learner_outputs", write_then_signal)
    out, args = tmp_path / "run", ["--seeds", "0-1", *QUICK, "--max-trials", "4"]
    assert main(out, *args) == 128 + signal.SIGTERM
    line = last_line(capsys)
    assert "stopped by SIGTERM while writing the outputs" in line and "summary.md not written" in line
    assert (out / "seed0" / "metrics.json").exists() and not (out / "seed1").exists()
    assert not (out / "summary.md").exists()
    monkeypatch.undo()
    assert main(out, *args) == 0  # the same command writes them
    assert (out / "summary.md").exists() and (out / "seed1" / "metrics.json").exists()
