"""SwingUpRun.run's per-update callback: once per update, after the checkpoint it says holds the update."""
from ctrnn_torchrl.learners import LearnerConfig, SwingUpRun, run as run_module


def test_on_update_is_called_once_per_update_after_its_checkpoint(tmp_path, monkeypatch):
    saves = []
    monkeypatch.setattr(run_module.SwingUpRun, "save", lambda self: saves.append(self.trial))
    calls = []
    run = SwingUpRun(tmp_path, [0, 1], LearnerConfig(epochs=1, trials_per_update=2), checkpoint_every=1e9,
                     write_figures=False, progress=False)
    run.open()
    run.run(6, on_update=lambda result: calls.append((run.trial, result["saved"], list(saves), len(result["balanced"]))))
    # no checkpoint due in between: only the last update's, once, before its callback
    assert calls == [(2, False, [], 2), (4, False, [], 2), (6, True, [6], 2)]
    assert saves == [6]
    run.run(6, on_update=calls.append)  # nothing left to do: no update, one checkpoint
    assert len(calls) == 3 and saves == [6, 6]
