"""recipes/sweep.py on a local Ray: a row per setting, the learners of the swing-up recipe bit for bit, a killed sweep resumed."""
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SWEEP = ROOT / "recipes" / "sweep.py"
TINY = ["--seeds", "0-1", "--sweep", "phi=20,50", "--set", "epochs=1", "trials_per_update=2", "--max-trials", "4",
        "--no-gif", "--checkpoint-every", "0"]
SETTINGS = {"phi20.0": "phi=20", "phi50.0": "phi=50"}
LEARNERS = [f"seed{s}_{label}" for label in SETTINGS for s in (0, 1)]
KEYS = ("returns", "stored", "eval_returns", "eval_balanced", "best_return", "learned_balance_trial", "trials_total")


from ctrnn_torchrl.recipes import pendulum_swingup as swingup_recipe  # noqa: E402  (SWEEP and
from ctrnn_torchrl.recipes import sweep as sweep_recipe  # noqa: E402  recipes/pendulum_swingup.py run these mains)


def metrics(out: Path) -> dict:
    return {name: json.loads((out / "tune" / name.split("_", 1)[1] / name / "metrics.json").read_text())
            for name in LEARNERS}


def snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def ray_address():
    """One local Ray of 2 CPUs for the module (the sweeps in this process use it; a subprocess joins it)."""
    ray = pytest.importorskip("ray")
    pytest.importorskip("ray.tune")
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT), *([old] if old else [])])  # the workers import this checkout
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()
        if old is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = old


@pytest.fixture(scope="module")
def alone(tmp_path_factory):
    """The swing-up recipe run alone, once per setting, with the same seeds."""
    out = {}
    for label, setting in SETTINGS.items():
        folder = tmp_path_factory.mktemp(f"alone_{label}")
        args = [a if a != "phi=20,50" else setting for a in TINY]
        assert swingup_recipe.main([*args, "--no-figures", "--out", str(folder)]) == 0
        for s in (0, 1):
            out[f"seed{s}_{label}"] = json.loads((folder / f"seed{s}_{label}" / "metrics.json").read_text())
    return out


@pytest.fixture(scope="module")
def whole(ray_address, tmp_path_factory):
    out = tmp_path_factory.mktemp("whole")
    assert sweep_recipe.main([*TINY, "--out", str(out)]) == 0
    return out


def test_a_sweep_has_a_row_per_setting_and_each_learner_as_the_recipe_alone(whole, alone):
    summary = (whole / "summary.md").read_text()
    for label in SETTINGS:
        assert f"| {label} | 2 |" in summary  # the per-setting row over its 2 seeds
    for name in LEARNERS:
        assert f"| {name} |" in summary
    got = metrics(whole)
    for name in LEARNERS:
        for key in KEYS:
            assert got[name][key] == alone[name][key], (name, key)
        folder = whole / "tune" / name.split("_", 1)[1]
        assert (folder / name / "learning_curve.png").stat().st_size > 1000
        assert (folder / name / "policy.pt").exists()
    for label in SETTINGS:  # Tune's progress: one row per update
        rows = (whole / "tune" / label / "progress.csv").read_text().splitlines()
        column = rows[0].split(",").index("trials")
        assert [r.split(",")[column] for r in rows[1:]] == ["2", "4"]


def test_a_sweep_killed_mid_way_resumes_to_the_same_learners_each_trial_once(ray_address, alone, tmp_path, capsys):
    out = tmp_path / "killed"
    # the driver SIGKILLed at Tune's third result (patched in from outside by tests/faults.py)
    cmd = [sys.executable, str(ROOT / "tests" / "faults.py"), "kill-at-result:3", str(SWEEP), *TINY, "--no-figures",
           "--out", str(out), "--address", ray_address]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        _, err = proc.communicate(timeout=300)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # whatever the killed driver left in its session
        except ProcessLookupError:
            pass
    assert proc.returncode == -signal.SIGKILL, err[-3000:]
    assert not (out / "summary.md").exists()
    assert any((out / "tune" / label / "checkpoint.pt").exists() for label in SETTINGS)
    code = sweep_recipe.main([*TINY, "--no-figures", "--out", str(out)])
    assert code == 0, capsys.readouterr().err[-3000:]  # (the trials' errors, named)
    got = metrics(out)
    for name in LEARNERS:
        for key in KEYS:
            assert got[name][key] == alone[name][key], (name, key)
        log = out / "tune" / name.split("_", 1)[1] / "logs" / name / "scalars" / "return.csv"
        assert [line.split(",")[0] for line in log.read_text().split()] == ["2", "4"]  # each update once
    summary = (out / "summary.md").read_text()
    assert all(f"| {label} | 2 |" in summary for label in SETTINGS)


def test_a_resume_needs_no_tune_checkpoint_folder_only_each_trials_own_checkpoint(whole, tmp_path, capsys):
    # A driver killed between Tune deleting a trial's older checkpoint folder (num_to_keep) and saving its
    # experiment state leaves a state that names a folder no longer there; Tune's own restore of that trial
    # then fails at every retry ("Could not recover from checkpoint as it does not exist"). The trials
    # resume from their own checkpoint.pt, so no Tune checkpoint folder may be needed.
    out = tmp_path / "copy"
    shutil.copytree(whole, out)
    for folder in (out / "tune").glob("*/checkpoint_*"):
        shutil.rmtree(folder)
    argv = list(TINY)
    argv[argv.index("--max-trials") + 1] = "6"  # a larger budget: the finished trials continue
    code = sweep_recipe.main([*argv, "--no-figures", "--out", str(out)])
    assert code == 0, capsys.readouterr().err[-3000:]
    got = metrics(out)
    for name in LEARNERS:
        assert got[name]["trials_total"] == 6, name
        log = out / "tune" / name.split("_", 1)[1] / "logs" / name / "scalars" / "return.csv"
        assert [line.split(",")[0] for line in log.read_text().split()] == ["2", "4", "6"]


def test_resuming_a_sweep_with_other_settings_is_refused_before_anything_changes(whole, capsys):
    before = snapshot(whole)
    changed = [a if a != "phi=20,50" else "phi=20,100" for a in TINY]
    assert sweep_recipe.main([*changed, "--out", str(whole)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "checkpoint" in err and "command" in err and "--out" in err and "phi100.0" in err
    assert snapshot(whole) == before


@pytest.mark.parametrize("argv, flag", [
    (["--num-cpus", "0"], "--num-cpus"),
    (["--num-cpus", "2", "--address", "auto"], "--num-cpus 2"),
    (["--threads", "0"], "--threads"),
    (["--max-failures", "-1"], "--max-failures"),
    (["--address", ""], "--address"),
    (["--checkpoint-every", "-1"], "--checkpoint-every"),
    (["--sweep", "lr=0.1,0.2"], "may differ"),
    (["--seeds", "3-1"], "--seeds 3-1"),
    (["--seeds", "0-1", "--logger", "mlflow"], "--logger mlflow"),
])
def test_bad_input_is_an_argparse_error_before_any_folder_is_made(tmp_path, capsys, argv, flag):
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as exit_info:
        sweep_recipe.build(["--out", str(out), *argv])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert flag in err and "Traceback" not in err
    assert not out.exists()


def test_without_ray_the_recipe_says_how_to_install_it_before_any_folder_is_made(tmp_path, capsys, monkeypatch):
    real = sweep_recipe.importlib.util.find_spec
    monkeypatch.setattr(sweep_recipe.importlib.util, "find_spec", lambda name: None if name == "ray" else real(name))
    with pytest.raises(SystemExit) as exit_info:
        sweep_recipe.build(["--out", str(tmp_path / "never"), *TINY])
    assert exit_info.value.code == 2
    assert 'pip install -e ".[ray]"' in capsys.readouterr().err
    assert not (tmp_path / "never").exists()


def test_resuming_a_sweep_with_another_logger_is_refused_before_anything_changes(whole, capsys):
    pytest.importorskip("tensorboard")
    before = snapshot(whole)
    assert sweep_recipe.main([*TINY, "--logger", "tensorboard", "--out", str(whole)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "logger: checkpoint 'csv', command 'tensorboard'" in err
    assert snapshot(whole) == before


def test_a_second_driver_on_one_out_is_refused_before_ray_is_asked(tmp_path, capsys):
    """3. One driver per sweep folder (each trial's own folder has its SwingUpRun's lock)."""
    fcntl = pytest.importorskip("fcntl")
    out = tmp_path / "sweep"
    out.mkdir()
    with open(out / "sweep.lock", "w") as held:  # a driver runs there: it holds the lock, its pid in the file
        fcntl.flock(held, fcntl.LOCK_EX)
        held.write("pid 4242 on elsewhere\n")
        held.flush()
        assert sweep_recipe.main([*TINY, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "pid 4242 on elsewhere" in err and str(out / "sweep.lock") in err
    assert [p.name for p in out.iterdir()] == ["sweep.lock"]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_stops_a_sweep_with_a_line_saying_where_and_no_summary(ray_address, tmp_path, sig):
    out, log = tmp_path / "stopped", tmp_path / "stderr.txt"
    argv = list(TINY)
    argv[argv.index("--max-trials") + 1] = "100000"
    cmd = [sys.executable, str(SWEEP), *argv, "--no-figures", "--out", str(out), "--address", ray_address]
    with open(log, "w") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while not all((out / "tune" / label / "checkpoint.pt").exists() for label in SETTINGS):
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()[-3000:]
            time.sleep(0.2)
        proc.send_signal(sig)
        proc.wait(timeout=300)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    err = log.read_text()
    assert proc.returncode == 128 + sig, err[-3000:]
    line = err.strip().splitlines()[-1]
    assert re.search(rf"stopped by {signal.Signals(sig).name}: 0 of 2 settings finished \(phi20\.0 at trial \d+, "
                     rf"phi50\.0 at trial \d+, of 100000 per learner; .*no summary written: resume with python ", line), line
    assert not (out / "summary.md").exists()
    if sig == signal.SIGTERM:  # (the resume itself: the test of a killed sweep)
        argv[argv.index("--max-trials") + 1] = "4"  # to a budget its trials have reached: done at once
        assert sweep_recipe.main([*argv, "--no-figures", "--out", str(out)]) == 0
        assert (out / "summary.md").exists()


def test_a_finished_trial_whose_records_were_deleted_is_written_again(whole, tmp_path, capsys):
    """Its records.pt gone, a rerun does not report a signal that never came: the trial writes its outputs again."""
    out = tmp_path / "copy"
    shutil.copytree(whole, out)
    (out / "tune" / "phi20.0" / "records.pt").unlink()
    code = sweep_recipe.main([*TINY, "--no-figures", "--out", str(out)])
    assert code == 0, capsys.readouterr().err[-3000:]
    assert (out / "tune" / "phi20.0" / "records.pt").exists() and (out / "summary.md").exists()
    assert metrics(out) == metrics(whole)


def test_an_address_no_cluster_answers_at_is_one_line_and_leaves_no_lock(tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "never"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, str(SWEEP), *TINY, "--address", "127.0.0.1:1", "--out", str(out)],
                          capture_output=True, text=True, timeout=300, env=env)  # a process with no Ray of its own
    assert proc.returncode == 1, proc.stderr[-2000:]
    err = proc.stderr.strip().splitlines()[-1]
    assert "no Ray cluster answers at 127.0.0.1:1" in err and "token" not in err.lower() and "Traceback" not in proc.stderr
    assert not out.exists()
