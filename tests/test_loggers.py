"""The run's TorchRL logger backends: csv and tensorboard log the same scalars; a missing backend is a one-line error."""
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from ctrnn_torchrl.learners import LearnerConfig, SwingUpRun
from ctrnn_torchrl.learners.run import LOGGER_PACKAGES, check_logger

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
CONFIG = LearnerConfig(epochs=1, trials_per_update=2)


def _recipe():
    from ctrnn_torchrl.recipes import pendulum_swingup  # recipes/pendulum_swingup.py runs its main

    return pendulum_swingup


def _train(out: Path, logger: str, *, resume_at: int | None = None, n: int = 2) -> None:
    """A tiny run of ``n`` learners to 4 trials; with ``resume_at``, finished there and resumed from its checkpoint."""
    for budget in ([resume_at, 4] if resume_at else [4]):
        run = SwingUpRun(out, list(range(n)), CONFIG, logger=logger, write_figures=False, progress=False)
        run.open()
        run.run(budget)
        run.finish()


def csv_scalars(folder: Path) -> dict:
    """``{name: [(step, value), ...]}`` of a TorchRL ``CSVLogger`` folder."""
    out = {}
    for path in sorted((folder / "scalars").glob("*.csv")):
        rows = [line.split(",") for line in path.read_text().split()]
        out[path.stem] = [(int(step), float(value)) for step, value in rows]
    return out


def tensorboard_scalars(folder: Path) -> dict:
    """``{name: [(step, value), ...]}`` of the tensorboard event files in ``folder`` (as TensorBoard reads them)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


@pytest.mark.parametrize("resume_at", [None, 2], ids=["fresh", "resumed"])
def test_csv_and_tensorboard_log_the_same_scalars(tmp_path, resume_at):
    pytest.importorskip("tensorboard")
    _train(tmp_path / "csv", "csv", resume_at=resume_at)
    _train(tmp_path / "tb", "tensorboard", resume_at=resume_at)
    for name in ("seed0", "seed1"):
        assert not (tmp_path / "tb" / "logs" / name / name).exists()  # one folder per learner, resumed or not
        csv = csv_scalars(tmp_path / "csv" / "logs" / name)
        tb = tensorboard_scalars(tmp_path / "tb" / "logs" / name)
        assert set(csv) == set(tb) >= {"return", "return_max", "best_return", "eval_return", "eval_balanced",
                                       "stored", "trials_stored", "success", "learned_balance"}
        for key, rows in csv.items():
            assert [step for step, _ in rows] == [2, 4], key  # one row per update, each once
            if key.startswith("seconds_"):  # wall times: no two runs share them
                continue
            # tensorboard stores float32: the same numbers, rounded to float32
            assert tb[key] == [(step, float(np.float32(value))) for step, value in rows], key
    # and the two learners' logs are their own
    assert csv_scalars(tmp_path / "csv" / "logs" / "seed0") != csv_scalars(tmp_path / "csv" / "logs" / "seed1")


def test_an_update_logs_its_losses_td_error_schedules_and_seconds_and_the_run_its_settings(tmp_path):
    _train(tmp_path, "csv")
    per_learner = {}
    for name in ("seed0", "seed1"):
        scalars = csv_scalars(tmp_path / "logs" / name)
        assert {"loss_prediction", "loss_value", "loss_action", "td_error_mean", "td_error_std", "sigma", "lr",
                "seconds_collect", "seconds_train", "seconds_eval", "stored", "trials_stored"} <= set(scalars)
        assert all(v >= 0 for key in ("td_error_std", "sigma", "lr", "seconds_train") for _, v in scalars[key])
        assert scalars["sigma"][0][1] == pytest.approx(CONFIG.sigma_start, rel=1e-3)
        assert scalars["lr"][0][1] == pytest.approx(CONFIG.lr)
        per_learner[name] = scalars["loss_value"]
        (path,) = (tmp_path / "logs" / name / "texts").glob("hparams*.txt")
        hparams = path.read_text()
        assert f"seed: {name[4:]}" in hparams and f"epochs: {CONFIG.epochs}" in hparams
    assert per_learner["seed0"] != per_learner["seed1"]  # each learner's own loss terms


@pytest.mark.parametrize("logger", ["tensorboard", "wandb", "mlflow"])
def test_a_missing_logger_package_is_a_one_line_error_naming_it(tmp_path, monkeypatch, capsys, logger):
    package = LOGGER_PACKAGES[logger]
    monkeypatch.setitem(sys.modules, package, None)  # find_spec and import now see no such package
    with pytest.raises(ImportError, match=rf"needs the package '{package}'.*pip install {package}"):
        SwingUpRun(tmp_path / "lib", [0], CONFIG, logger=logger, progress=False)
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as exit_info:
        _recipe().build(["--out", str(out), "--logger", logger])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert f"--logger {logger}" in err[-1] and f"'{package}'" in err[-1] and f"pip install {package}" in err[-1]
    assert not any("Traceback" in line for line in err)
    assert not out.exists() and not (tmp_path / "lib").exists()


def test_mlflow_with_several_learners_is_refused_before_anything_starts(tmp_path):
    if importlib.util.find_spec("mlflow") is None:
        with pytest.raises(ImportError, match="mlflow"):
            check_logger("mlflow", 2)
        return
    with pytest.raises(ValueError, match="one learner per process"):
        SwingUpRun(tmp_path, [0, 1], CONFIG, logger="mlflow", progress=False)
    check_logger("mlflow", 1)


def test_an_unknown_logger_is_refused():
    with pytest.raises(ValueError, match="logger must be one of"):
        check_logger("neptune")


def test_wandb_logs_each_learner_to_its_own_offline_run(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_SILENT", "true")
    _train(tmp_path, "wandb")
    runs = sorted((tmp_path / "logs" / "wandb").glob("offline-run-*"))
    # seed0 and seed1 each in a run of its own (a second wandb.init used to finish the first run and leave
    # the second without data, every learner's rows in the first)
    assert len(runs) == 2 and all(len(list(r.glob("run-*.wandb"))) == 1 for r in runs)


def test_mlflow_logs_one_learner(tmp_path):
    pytest.importorskip("mlflow")
    _train(tmp_path, "mlflow", n=1)
    files = {p.name: p for p in (tmp_path / "logs").rglob("*") if p.parent.name == "metrics"}
    rows = [line.split() for line in files["return"].read_text().splitlines()]
    assert [int(step) for _, _, step in rows] == [2, 4]
