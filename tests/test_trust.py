"""Runs a user can trust, round three: no file runs code when it is loaded, no diverged learner passes as a result,
and the rest of the defects found, each a one-line error or a right state."""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from ctrnn_torchrl.lifecycle import UnsafeFile
from tests.helpers import benchmark

ROOT = Path(__file__).resolve().parents[1]


class Planted:
    """A pickle whose loading would run a command: it touches ``marker``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def plant(path: Path, marker: Path, **extra) -> Path:
    """A ``.pt`` file that looks like one of the package's and carries :class:`Planted`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({**extra, "payload": Planted(marker)}, path)
    return path


def one_line(text: str) -> str:
    lines = [line for line in text.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in text, text
    return lines[0]


# ----------------------------------------------------------------------------- 1. loading runs nothing


def test_load_policy_refuses_a_file_that_would_run_code(tmp_path):
    from ctrnn_torchrl import load_policy

    marker = tmp_path / "ran"
    path = plant(tmp_path / "policy.pt", marker, format="ctrnn_torchrl.policy/1")
    with pytest.raises(UnsafeFile) as err:
        load_policy(path)
    assert not marker.exists()
    assert "refused" in one_line(str(err.value)) and str(path) in str(err.value)


def test_play_refuses_it_before_anything_runs(tmp_path, capsys):
    from ctrnn_torchrl.recipes.play import main

    marker = tmp_path / "ran"
    path = plant(tmp_path / "policy.pt", marker, format="ctrnn_torchrl.agent/1")
    with pytest.raises(SystemExit) as exit_:
        main([str(path), "--out", str(tmp_path / "x.gif")])
    assert exit_.value.code == 2 and not marker.exists() and not (tmp_path / "x.gif").exists()
    assert "refused" in capsys.readouterr().err.strip().splitlines()[-1]


def test_a_planted_run_checkpoint_is_refused_on_resume(tmp_path):
    from ctrnn_torchrl.learners import CheckpointError, LearnerConfig, SwingUpRun

    marker = tmp_path / "ran"
    plant(tmp_path / "checkpoint.pt", marker, format="ctrnn_torchrl.run/2")
    run = SwingUpRun(tmp_path, [0], LearnerConfig(epochs=1), progress=False)
    with pytest.raises(CheckpointError) as err:
        run.check_resumable()
    assert not marker.exists() and "refused" in one_line(str(err.value))


def test_a_planted_agent_checkpoint_is_refused_on_resume(tmp_path):
    from ctrnn_torchrl.agents import AgentRun, Task
    from ctrnn_torchrl.lifecycle import CheckpointError
    from ctrnn_torchrl.recipes.ppo_pomdp import PPOAgent, PPOConfig

    marker = tmp_path / "ran"
    plant(tmp_path / "checkpoint.pt", marker, format="ctrnn_torchrl.agent_run/1")
    run = AgentRun(PPOAgent, PPOConfig(), Task("Pendulum-v1", (2,)), "gru", {}, 8, 0, tmp_path, progress=False)
    with pytest.raises(CheckpointError) as err:
        run.execute()
    assert not marker.exists() and "refused" in one_line(str(err.value))


def test_a_planted_sweep_record_is_refused(tmp_path):
    from ctrnn_torchrl.learners.sweep import SweepError, _read_records

    marker = tmp_path / "ran"
    path = plant(tmp_path / "records.pt", marker, format="ctrnn_torchrl.sweep/1")
    with pytest.raises(SweepError) as err:
        _read_records(path)
    assert not marker.exists() and "refused" in one_line(str(err.value))


def test_the_regression_benchmark_refuses_a_planted_record(tmp_path, capsys):
    regression = benchmark("regression")
    marker = tmp_path / "ran"
    good = tmp_path / "good.pt"
    torch.save({"a": torch.ones(2)}, good)
    bad = plant(tmp_path / "bad.pt", marker)
    assert regression.compare(str(good), str(bad)) == 2
    assert not marker.exists() and "refused" in capsys.readouterr().err


def test_the_files_the_package_writes_load_with_weights_only(tmp_path):
    """Its own checkpoints, policies and records need nothing weights_only refuses (the shipped policy too)."""
    from ctrnn_torchrl.learners import LearnerConfig, SwingUpRun
    from ctrnn_torchrl.learners.run import CHECKPOINT_TYPES
    from ctrnn_torchrl.modules.policy import shipped_policies

    run = SwingUpRun(tmp_path, [0], LearnerConfig(epochs=1, trials_per_update=2), write_figures=False, progress=False)
    run.open()
    run.run(max_trials=2)
    run.finish()
    from ctrnn_torchrl.lifecycle import load_file

    load_file(tmp_path / "checkpoint.pt", allow=CHECKPOINT_TYPES)  # its records' classes (and a TensorDict's own)
    for path in [tmp_path / "policy.pt", tmp_path / "final_policy.pt", *shipped_policies().values()]:
        torch.load(path, weights_only=True)


# ----------------------------------------------------------------------------- 2. no diverged learner as a result


def _strict(path: Path) -> dict:
    def refuse(name):
        raise AssertionError(f"{path}: a bare {name} in metrics.json")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_a_learner_driven_beyond_bound_stops_and_says_so(tmp_path, capsys):
    from ctrnn_torchrl.recipes.pendulum_swingup import main

    code = main(["--seed", "0", "--max-trials", "16", "--set", "lr=1e6", "epochs=2", "--out", str(tmp_path),
                 "--no-gif", "--no-figures", "--no-progress"])
    assert code == 0
    err = capsys.readouterr().err
    assert "learner seed0 diverged at trial 8" in err and "beyond 1e+06" in err
    m = _strict(tmp_path / "metrics.json")
    assert m["diverged"]["trial"] == 8 and "beyond" in m["diverged"]["cause"]
    assert not (tmp_path / "final_policy.pt").exists() and not (tmp_path / "policy.pt").exists()
    assert "diverged at trial 8" in (tmp_path / "summary.md").read_text()


def test_in_a_batch_the_others_go_on_and_no_policy_file_holds_a_non_finite_weight(tmp_path, monkeypatch):
    from ctrnn_torchrl.learners import BatchedLearners, LearnerConfig, SwingUpRun

    real, calls = BatchedLearners.update, [0]

    def update(self):  # learner 1's weights turn NaN in the second update
        out = real(self)
        calls[0] += 1
        if calls[0] == 2:
            with torch.no_grad():
                self.params["w_rec"][1].fill_(float("nan"))
        return out

    monkeypatch.setattr(BatchedLearners, "update", update)
    run = SwingUpRun(tmp_path, [0, 1], LearnerConfig(epochs=1, trials_per_update=2), write_figures=False,
                     progress=False)
    run.open()
    run.run(max_trials=8)
    assert run.records[1].diverged == {"trial": 4, "cause": "weights w_rec non-finite"}
    assert len(run.records[0].evals) == 4 and len(run.records[1].evals) == 1  # the other went on
    run.finish()
    assert _strict(tmp_path / "seed1" / "metrics.json")["diverged"]["trial"] == 4
    assert (tmp_path / "seed0" / "final_policy.pt").exists() and not (tmp_path / "seed1" / "final_policy.pt").exists()
    from ctrnn_torchrl import load_policy

    for path in tmp_path.rglob("*policy.pt"):
        load_policy(path)  # finite, or it would refuse


def test_ppo_driven_beyond_bound_stops_with_a_line_and_no_policy(tmp_path, capsys):
    from ctrnn_torchrl.recipes.ppo_pomdp import main

    args = ["--env-id", "Pendulum-v1", "--core", "gru", "--num-envs", "2", "--steps", "64", "--batch-size", "64",
            "--seq-len", "32", "--epochs", "1", "--hidden", "8", "--head", "16", "--frames", "512", "--evals", "1",
            "--eval-episodes", "2", "--no-progress", "--lr", "1e6", "--out", str(tmp_path)]
    assert main(args) == 0
    assert "diverged at 128 frames" in capsys.readouterr().err
    m = _strict(tmp_path / "gru" / "seed0" / "metrics.json")
    assert m["diverged"]["frames"] == 128 and m["final_eval_return"] is None
    assert not (tmp_path / "gru" / "seed0" / "policy.pt").exists()
    assert "diverged" in (tmp_path / "summary.md").read_text()


def test_a_policy_file_with_non_finite_weights_is_refused_to_write_to_load_and_to_play(tmp_path, capsys):
    from ctrnn_torchrl import load_policy, save_policy
    from ctrnn_torchrl.learners import BatchedLearners, LearnerConfig
    from ctrnn_torchrl.recipes.play import main

    policy = BatchedLearners([0], LearnerConfig(epochs=1)).policy_of(0)
    good = tmp_path / "good.pt"
    save_policy(policy, good)
    with torch.no_grad():
        policy[0].cell.w_rec.fill_(float("inf"))
    with pytest.raises(ValueError, match="not finite"):
        save_policy(policy, tmp_path / "bad.pt")
    state = torch.load(good, weights_only=True)
    state["weights"]["w_rec"].fill_(float("nan"))
    bad = tmp_path / "bad.pt"
    torch.save(state, bad)
    with pytest.raises(ValueError, match="not finite"):
        load_policy(bad)
    with pytest.raises(SystemExit):
        main([str(bad), "--out", str(tmp_path / "x.gif")])
    assert "not finite" in capsys.readouterr().err and not (tmp_path / "x.gif").exists()


def test_metrics_json_is_strict_json():
    from ctrnn_torchrl.lifecycle import finite_json

    assert json.dumps(finite_json({"value_max": float("nan"), "x": [math.inf]})) == '{"value_max": null, "x": [null]}'


# ----------------------------------------------------------------------------- 3. the rest


def test_an_extended_run_interrupted_shows_no_earlier_end(tmp_path):
    from ctrnn_torchrl.learners import LearnerConfig, SwingUpRun

    config = LearnerConfig(epochs=1, trials_per_update=2)
    first = SwingUpRun(tmp_path, [0], config, write_figures=False, progress=False)
    first.open()
    first.run(max_trials=2)
    first.finish()
    assert (tmp_path / "metrics.json").exists() and (tmp_path / "summary.md").exists()
    more = SwingUpRun(tmp_path, [0], config, write_figures=False, progress=False)
    more.open()
    more.run(max_trials=8, on_update=lambda result: setattr(more, "_stop", signal.SIGINT))
    more.close()
    assert more.stopped_by == signal.SIGINT and more.trial == 4
    for name in ("metrics.json", "summary.md", "policy.pt", "final_policy.pt"):
        assert not (tmp_path / name).exists(), name


@pytest.mark.parametrize("args, message", [
    (["--set", "psi=1e308"], "psi must be a finite number > 0 and <= 3.403e+38"),
    (["--set", "capacity=1000000000"], "would need"),
    (["--set", "lr=1", "lr=2"], "lr is set twice"),
])
def test_the_swingups_bad_settings_are_one_line_before_any_folder(tmp_path, capsys, args, message):
    from ctrnn_torchrl.recipes.pendulum_swingup import main

    with pytest.raises(SystemExit) as exit_:
        main([*args, "--out", str(tmp_path / "new")])
    assert exit_.value.code == 2 and not (tmp_path / "new").exists()
    assert message in capsys.readouterr().err.strip().splitlines()[-1]


@pytest.mark.parametrize("out, message", [("folder", "a folder; name the GIF"), ("ro/x.gif", "cannot write there")])
def test_play_refuses_an_out_it_cannot_write_in_one_line(tmp_path, capsys, out, message):
    from ctrnn_torchrl.recipes.play import main

    (tmp_path / "folder").mkdir()
    (tmp_path / "ro").mkdir(mode=0o555)
    if os.geteuid() == 0 and out.startswith("ro"):
        pytest.skip("root writes everywhere")
    with pytest.raises(SystemExit) as exit_:
        main(["swingup-seed13", "--seconds", "1", "--out", str(tmp_path / out)])
    assert exit_.value.code == 2 and message in capsys.readouterr().err
    assert not list(tmp_path.rglob("*.tmp.gif"))


def test_play_refuses_a_gif_beyond_memory_up_front(tmp_path, capsys):
    from ctrnn_torchrl.recipes.play import main

    with pytest.raises(SystemExit):
        main(["swingup-seed13", "--seconds", "1e9", "--out", str(tmp_path / "x.gif")])
    assert "would need" in capsys.readouterr().err


def test_a_gif_that_cannot_be_written_leaves_no_tmp_and_says_so_in_one_line(tmp_path):
    from ctrnn_torchrl import load_policy
    from ctrnn_torchrl._io import WriteError
    from ctrnn_torchrl.analysis.animation import write_swingup_gif

    (tmp_path / "x.gif").mkdir()  # a folder where the GIF would go
    with pytest.raises(WriteError) as err:
        write_swingup_gif(load_policy("swingup-seed13"), tmp_path / "x.gif", seconds=1.0)
    one_line(str(err.value))
    assert not list(tmp_path.rglob("*.tmp.gif"))


def test_the_report_on_a_corrupt_metrics_file_is_one_line(tmp_path, capsys):
    from ctrnn_torchrl.recipes.sac_pomdp import main

    (tmp_path / "ctrnn" / "seed0").mkdir(parents=True)
    (tmp_path / "ctrnn" / "seed0" / "metrics.json").write_text('{"core": "ctr')
    with pytest.raises(SystemExit) as exit_:
        main(["--report", str(tmp_path)])
    assert exit_.value.code == 2 and "metrics.json" in capsys.readouterr().err.strip().splitlines()[-1]


def test_a_tagged_policy_file_without_its_cell_is_a_value_error(tmp_path):
    from ctrnn_torchrl import load_policy

    torch.save({"format": "ctrnn_torchrl.policy/1", "weights": {}}, tmp_path / "p.pt")
    with pytest.raises(ValueError, match="without cell"):
        load_policy(tmp_path / "p.pt")


def test_ctrl_c_while_the_recipe_imports_is_one_line_and_130(monkeypatch, capsys):
    import importlib

    from ctrnn_torchrl import recipes

    def interrupted(name):
        raise KeyboardInterrupt

    monkeypatch.setattr(importlib, "import_module", interrupted)
    assert recipes.run("ppo_pomdp", []) == 130
    assert "interrupted while starting" in one_line(capsys.readouterr().err)


def test_hide_takes_the_indices_its_message_lists():
    from ctrnn_torchrl.agents import plan
    from ctrnn_torchrl.recipes.ppo_pomdp import PPOAgent

    assert plan(PPOAgent, ["--env-id", "Pendulum-v1", "--hide", "-1", "--out", "/tmp/never"]).task.hide == (2,)


def test_gyms_set_is_the_swingups_parser():
    from ctrnn_torchrl.recipes.gym_pomdp import parse_set

    assert parse_set(["lr_end=0.001", "tau_feedback=1.0"]) == {"lr_end": 0.001, "tau_feedback": 1.0}
    assert parse_set(["tau_feedback=None", "tau=[5, 1, 1, 5, 5, 5]"])["tau"] == (5, 1, 1, 5, 5, 5)
    with pytest.raises(ValueError, match="lr_end"):
        parse_set(["lr_end=fast"])


def test_the_suite_fails_without_the_kernels_when_they_are_required(tmp_path):
    (tmp_path / "test_one.py").write_text("def test_one():\n    pass\n")
    (tmp_path / "conftest.py").write_text((ROOT / "tests" / "conftest.py").read_text())
    env = {**os.environ, "CTRNN_TORCHRL_REQUIRE_NATIVE": "1", "CTRNN_TORCHRL_NATIVE": "0",
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(tmp_path)],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert proc.returncode != 0 and "CTRNN_TORCHRL_REQUIRE_NATIVE=1" in proc.stdout + proc.stderr
    env["CTRNN_TORCHRL_NATIVE"] = "1"
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(tmp_path)],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
