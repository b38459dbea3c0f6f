"""The swing-up recipe as a user runs it: outputs, strict resume, exact logs after a kill, every bad input refused."""
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "pendulum_swingup.py"
FAULTS = ROOT / "tests" / "faults.py"  # runs the recipe with a fault patched in from outside
QUICK = ["--set", "epochs=2", "train_trials=3", "trials_per_update=2", "--no-gif", "--no-figures"]


def _load():
    spec = importlib.util.spec_from_file_location("swingup_recipe", RECIPE)
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    return recipe


recipe = _load()


def run(out, *args, env=None, check=True, fault=None):
    launch = [str(FAULTS), fault, str(RECIPE)] if fault else [str(RECIPE)]
    cmd = [sys.executable, *launch, "--out", str(out), "--checkpoint-every", "0", *args]
    # this checkout's package, not whichever one the interpreter has installed (another worktree's)
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": path, **(env or {})})
    if check and proc.returncode:
        raise AssertionError(f"{cmd} exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    return proc


def snapshot(folder: Path) -> dict:
    """Every file's bytes (the checkpoint's too): to show that a refused command changed nothing."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def logs(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_text() for p in sorted((folder / "logs").rglob("*.csv"))}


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


@pytest.mark.parametrize("changed", [
    ["--set", "epochs=2", "train_trials=3", "trials_per_update=2", "phi=20"],
    ["--set", "epochs=1", "train_trials=3", "trials_per_update=2"],
    ["--set", "epochs=2", "train_trials=3", "trials_per_update=4"],
    ["--set", "epochs=2", "train_trials=3", "trials_per_update=2", "--sweep", "phi=20.0"],
    ["--set", "epochs=2", "train_trials=3", "trials_per_update=2", "--no-context"],
    ["--set", "epochs=2", "train_trials=3", "trials_per_update=2", "--full-observation"],
    ["--set", "epochs=2", "train_trials=3", "trials_per_update=2", "--preset", "paper"],
])
def test_resuming_with_other_settings_is_refused_before_anything_changes(tmp_path, changed):
    out = tmp_path / "run"
    run(out, "--seeds", "0-1", "--max-trials", "4", *QUICK)
    before = snapshot(out)
    proc = run(out, "--seeds", "0-1", "--max-trials", "8", "--no-gif", "--no-figures", *changed, check=False)
    assert proc.returncode == 2
    message = proc.stderr.strip().splitlines()[-1]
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
