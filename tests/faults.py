"""Fault injection from the test side: ``python tests/faults.py FAULT SCRIPT ARGS...`` runs SCRIPT as ``__main__``
with FAULT patched into the library from outside (the package itself has no hooks for it); in a test's own
process, ``install(FAULT, monkeypatch.setattr)``.

FAULT is one of (``none``: no fault, the script as it is):

- ``kill-after-save:N``: SIGKILL right after the N-th run checkpoint is written (``SwingUpRun.save``);
- ``kill-after-agent-save:N``: SIGKILL right after the N-th agent run checkpoint is written (``AgentRun._save``);
- ``kill-at-log:NAME:STEP``: SIGKILL as learner NAME's CSV logger is about to write its row of STEP
  (the learners before it in the batch have written theirs);
- ``kill-at-result:N``: SIGKILL the sweep's driver at Tune's N-th trial result;
- ``enospc-at-save:N``: the N-th run checkpoint hits a full disk: ``torch.save`` writes a few bytes,
  then fails as it does on a full disk (``OSError(ENOSPC)`` writing to a file object; its
  ``RuntimeError: ... unexpected pos`` writing to a path).
"""
from __future__ import annotations

import errno
import os
import runpy
import signal
import sys


def _kill() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def install(fault: str, patch=setattr) -> None:
    """Patches FAULT in with ``patch(owner, name, value)`` (``setattr``, or pytest's ``monkeypatch.setattr``)."""
    kind, _, arg = fault.partition(":")
    if kind == "none":
        return
    if kind == "kill-after-save":
        from ctrnn_torchrl.learners.run import SwingUpRun

        real, count = SwingUpRun.save, [0]

        def save(self):
            real(self)
            count[0] += 1
            if count[0] == int(arg):
                _kill()

        patch(SwingUpRun, "save", save)
    elif kind == "kill-after-agent-save":
        from ctrnn_torchrl.agents.run import AgentRun

        real_agent_save, saves = AgentRun._save, [0]

        def agent_save(self, *args, **kwargs):
            real_agent_save(self, *args, **kwargs)
            saves[0] += 1
            if saves[0] == int(arg):
                _kill()

        patch(AgentRun, "_save", agent_save)
    elif kind == "kill-at-log":
        from torchrl.record.loggers.csv import CSVLogger

        name, at = arg.rsplit(":", 1)
        real_log = CSVLogger.log_scalar

        def log_scalar(self, key, value, step=None):
            if self.exp_name == name and step == int(at):
                _kill()
            return real_log(self, key, value, step)

        patch(CSVLogger, "log_scalar", log_scalar)
    elif kind == "kill-at-result":
        from ray import tune

        class KillAtResult(tune.Callback):
            results = 0

            def on_trial_result(self, iteration, trials, trial, result, **info) -> None:
                self.results += 1
                if self.results == int(arg):
                    _kill()

        class RunConfig(tune.RunConfig):  # what the sweep builds its Tuner with, plus the callback
            def __post_init__(self):
                getattr(super(), "__post_init__", lambda: None)()
                self.callbacks = [*(self.callbacks or []), KillAtResult()]

        patch(tune, "RunConfig", RunConfig)
    elif kind == "enospc-at-save":
        import torch

        real_save, count = torch.save, [0]

        def fake_save(obj, f, *args, **kwargs):
            target = os.fspath(f) if isinstance(f, (str, os.PathLike)) else getattr(f, "name", "")
            if str(target).endswith("checkpoint.pt.tmp"):
                count[0] += 1
                if count[0] == int(arg):
                    if isinstance(f, (str, os.PathLike)):
                        with open(f, "wb") as out:
                            out.write(b"PK\x03\x04" + bytes(60))
                        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 64 vs 0")
                    f.write(b"PK\x03\x04" + bytes(60))
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return real_save(obj, f, *args, **kwargs)

        patch(torch, "save", fake_save)
    else:
        raise SystemExit(f"faults.py: unknown fault {fault!r}")


if __name__ == "__main__":
    fault, script, *rest = sys.argv[1:]
    install(fault)
    sys.argv = [script, *rest]
    if script.startswith("ctrnn-"):  # a console script, by its name
        from ctrnn_torchrl.recipes import RECIPES, run

        raise SystemExit(run(RECIPES[script]))
    runpy.run_path(script, run_name="__main__")
