"""How long a memory core carries a pulse: the trace a cue leaves in its features, step by step.

:func:`pulse_retention` runs a core (any of :func:`~ctrnn_torchrl.modules.cores.make_core`'s, or a
TensorDict module with the same keys) on two sequences that differ only at the first step, a pulse of
``+scale`` and of ``-scale`` followed by zeros, as the cue tasks (:class:`~ctrnn_torchrl.envs.CueMemoryEnv`)
show it, and returns the distance between its two feature sequences at every step. A core whose
features no longer differ at step ``k`` has lost the cue there: no head on top of it can answer a
question ``k`` steps after the cue until training changes the core (a GRU at its init loses a cue
within 25 steps and can still learn to hold it for 50: ``docs/suite.md``).
"""
from __future__ import annotations

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.modules import set_recurrent_mode

__all__ = ["pulse_retention"]


@torch.no_grad()
def pulse_retention(core: TensorDictModuleBase, steps: int, *, input_size: int = 1, scale: float = 1.0,
                    in_key="observation", out_key=None) -> torch.Tensor:
    """The Euclidean distance between ``core``'s features after a pulse of ``+scale`` and of ``-scale``, per step.

    Args:
        core: a core reading ``in_key`` and ``"is_init"``, writing ``out_key``; run in recurrent mode from
            its zero state.
        steps: the sequence's length (the pulse at step 0, zeros after it).

    Keyword Args:
        input_size: the last dim of ``in_key`` (the core's input size). Defaults to 1 (a cue task's).
        scale: the pulse's size, on every input entry (a cue of ``±1`` normalised by a running
            statistic is larger: ``±7`` for a cue seen once in 51 steps).
        in_key: the core's input. Defaults to ``"observation"``.
        out_key: the features compared. Defaults to the core's first out-key that is not a state.

    Returns:
        A tensor of ``steps`` distances: entry ``t`` is how far apart the two runs' features are at step ``t``.

    Examples:
        >>> from ctrnn_torchrl.modules.cores import make_core
        >>> _ = torch.manual_seed(0)
        >>> slow = pulse_retention(make_core("ctrnn", 1, 16, prefix="a", settings={"tau": 50.0}), 51, scale=7.0)
        >>> bool(slow[50] > 0.01), pulse_retention(make_core("mlp", 1, 16, prefix="a"), 3)[1:].tolist()
        (True, [0.0, 0.0])
    """
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
        raise ValueError(f"steps must be an int >= 1, got {steps!r}.")
    if out_key is None:
        outs = [k for k in core.out_keys if not (isinstance(k, tuple) and k[0] == "next")]
        if not outs:
            raise ValueError(f"the core writes no features to compare (out_keys {core.out_keys}): give out_key.")
        out_key = outs[0]
    obs = torch.zeros(2, steps, input_size)
    obs[0, 0], obs[1, 0] = scale, -scale
    is_init = torch.zeros(2, steps, 1, dtype=torch.bool)
    is_init[:, 0] = True
    with set_recurrent_mode(True):
        out = core(TensorDict({in_key: obs, "is_init": is_init}, [2, steps]))
    if out_key not in out.keys(include_nested=True):
        raise KeyError(f"the core wrote no {out_key!r} (it wrote {sorted(map(str, out.keys(True, True)))}).")
    features = out[out_key]
    return (features[0] - features[1]).flatten(1).norm(dim=-1)
