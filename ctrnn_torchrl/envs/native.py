"""A whole rollout of the CTRNN policy on the swing-up pendulum in one native call.

:meth:`BatchedLearners.collect <ctrnn_torchrl.learners.BatchedLearners.collect>`
would run ``env.rollout(max_steps, policy, break_when_any_done=False)``: per control
step, TorchRL's step machinery, six transforms, the module, the head, the
noise and the env's integrator, about 1 ms of dispatch for a few microseconds
of arithmetic. Where the env is :func:`~ctrnn_torchrl.envs.make_swingup_env`'s
composition (plus the module's primer) and the native kernels are built, the
same rollout runs as one C loop (:mod:`ctrnn_torchrl._native`) and this module
assembles the tensordict ``env.rollout`` would return: the same keys, shapes
and dtypes, the same values to float rounding (``tests/test_fast_rollout.py``),
a pendulum reset and run on after an over-rotation as the rollout does. The
network is any module with the :class:`~ctrnn_torchrl.modules.CTRNNCell`
attributes (the env floor does not import the modules).
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDict
from torchrl.envs import Compose, InitTracker, RewardSum, StepCounter, TensorDictPrimer, TransformedEnv

from .. import _native
from .pendulum import OVER_ROTATION, SwingUpPendulumEnv
from .transforms import _MAPPINGS, AngleOnlyObservation

__all__ = ["swingup_kernel_env", "native_rollout", "cell_weights", "policy_rollout"]

_MAPPING_CODE = {_MAPPINGS["linear"]: 0, _MAPPINGS["wrapped"]: 1}


def swingup_kernel_env(env) -> dict | None:
    """The env's parameters for the native rollout, or ``None`` if the env is not one it reproduces.

    It reproduces ``make_swingup_env(...)`` with a ``TensorDictPrimer`` appended:
    a :class:`~ctrnn_torchrl.envs.SwingUpPendulumEnv` under exactly
    ``StepCounter``, ``AngleOnlyObservation`` (``"linear"`` or ``"wrapped"``),
    ``InitTracker``, ``RewardSum`` and primers; anything else runs through
    ``env.rollout``.
    """
    if not isinstance(env, TransformedEnv) or type(env.base_env) is not SwingUpPendulumEnv:
        return None
    base = env.base_env
    transforms = list(env.transform) if isinstance(env.transform, Compose) else [env.transform]
    kinds = [type(t) for t in transforms]
    primers = [t for t in transforms if type(t) is TensorDictPrimer]
    if kinds[:4] != [StepCounter, AngleOnlyObservation, InitTracker, RewardSum] or len(primers) != len(kinds) - 4:
        return None
    counter, observation = transforms[0], transforms[1]
    if observation.mapping not in _MAPPING_CODE or counter.max_steps is None or counter.update_done is False:
        return None
    if base.device.type != "cpu" or base.dtype != torch.float32:
        return None
    return {
        "batch_size": tuple(env.batch_size),
        "max_steps": int(counter.max_steps),
        "mapping": _MAPPING_CODE[observation.mapping],
        "velocity_scale": observation.velocity_scale,
        "params": (base._a, base._b, base.control_period / base.substeps, base.inertia, base.max_torque),
        "substeps": base.substeps,
        "integrator": 0 if base.integrator == "rk4" else 1,
    }


WEIGHTS = ("w_in", "w_rec", "b_hidden", "w_out", "b_out")


def cell_weights(cell) -> list[torch.Tensor]:
    """The kernel's parameters of a cell holding stacked parameters ``[E, ...]`` (or one network's, then
    ``E = 1``): the five weights, then the leak ``decay``, ``gain`` and ``offset`` of Eq. 10 (``[E, S]``
    each), float32 and contiguous."""
    with torch.no_grad():
        w = [getattr(cell, name) for name in WEIGHTS]
        if w[0].dim() not in (2, 3):
            raise ValueError(f"expected parameters [E, ...] or one network's, got w_in of shape {tuple(w[0].shape)}.")
        rate = cell.dt / cell.tau
        gain = rate * cell.psi
        coef = [1.0 - rate, gain, -0.5 * gain]
        out = [t.detach().to(torch.float32).contiguous() for t in (*w, *coef)]
        return [t.unsqueeze(0) for t in out] if w[0].dim() == 2 else out


# What the rollout kernel writes, [E, B, T, ...]: name -> (dtype, the trailing size: observations, units or none).
_OUTPUTS = {
    "obs": (torch.float32, "obs"), "theta": (torch.float32, None), "theta_dot": (torch.float32, None),
    "state": (torch.float32, "units"), "episode_reward": (torch.float32, None), "act": (torch.float32, "units"),
    "next_state": (torch.float32, "units"), "action": (torch.float32, None), "next_obs": (torch.float32, "obs"),
    "next_theta": (torch.float32, None), "next_theta_dot": (torch.float32, None), "reward": (torch.float32, None),
    "next_episode_reward": (torch.float32, None), "step_count": (torch.int64, None),
    "next_step_count": (torch.int64, None), "is_init": (torch.uint8, None), "terminated": (torch.uint8, None),
    "truncated": (torch.uint8, None),
}


def rollout_kernel_args(spec: dict, cell, steps: int, noise: torch.Tensor, *,
                        value_index: int, action_index: int, action_low: float, action_high: float):
    """The ``rollout`` kernel's arguments and its output buffers, for :func:`native_rollout` (or a benchmark
    that times the bare call): ``lib.rollout(*args)`` fills the tensors of ``outs`` (by name). ``args`` point
    into ``outs`` and into the tensors of ``keep``: hold all three while the kernel may run."""
    obs_size = 1 if spec["velocity_scale"] is None else 2
    if cell.input_size != obs_size:
        raise ValueError(f"the cell takes {cell.input_size} inputs, the env observes {obs_size}.")
    params = cell_weights(cell)
    n = params[0].shape[0]
    total = math.prod(spec["batch_size"])
    if total % n:
        raise ValueError(f"{n} networks do not divide a batch of {tuple(spec['batch_size'])} pendulums.")
    k, T = total // n, int(steps)
    noise = noise.to(torch.float32).reshape(n, k, -1).contiguous()
    size = {"obs": (obs_size,), "units": (cell.state_size,), None: ()}
    outs = {name: torch.empty(n, k, T, *size[extra], dtype=dtype) for name, (dtype, extra) in _OUTPUTS.items()}
    gravity, damping, h, inertia, max_torque = spec["params"]
    rollout = _native.Rollout(
        value_unit=value_index, action_unit=action_index, noise_steps=noise.shape[-1], max_steps=spec["max_steps"],
        substeps=spec["substeps"], integrator=spec["integrator"], mapping=spec["mapping"], gravity=gravity,
        damping=damping, h=h, inertia=inertia, max_torque=max_torque, velocity_scale=spec["velocity_scale"] or 0.0,
        action_low=action_low, action_high=action_high, over_rotation=OVER_ROTATION, noise=_native.ptr(noise),
        **{name: _native.ptr(t) for name, t in outs.items()},
    )
    shape = _native.Shape(n, k, T, obs_size, cell.hidden_size, cell.state_size, len(cell._rec_idx),
                          _native.ptr(cell._rec_idx))
    return (shape, _native.net(params), rollout), outs, (params, noise, cell._rec_idx)


def native_rollout(
    spec: dict,
    cell,
    steps: int,
    noise: torch.Tensor,
    *,
    value_index: int,
    action_index: int,
    prediction_index: int | None,
    action_low: float,
    action_high: float,
    keys: dict,
) -> TensorDict:
    """``steps`` control steps of the CTRNN policy (stacked parameters ``[E, ...]`` on ``cell``) on the pendulum.

    Args:
        spec: :func:`swingup_kernel_env` of the env (its batch is ``(E,)`` or ``(E, B)``).
        cell: the :class:`~ctrnn_torchrl.modules.CTRNNCell`, holding the learners'
            stacked parameters (inside ``params.to_module(cell)``).
        steps: the rollout length.
        noise: the action noise ``batch + (L,)`` in action units, indexed by the step count.

    Keyword Args:
        value_index, action_index, prediction_index: the output units the head reads.
        action_low, action_high: the action range.
        keys: the tensordict keys: ``observation``, ``state``, ``output``,
            ``context``, ``prediction``, ``value``, ``action``.

    Returns:
        the rollout ``batch + (steps,)``, as ``env.rollout(steps, policy, break_when_any_done=False)``.
    """
    lib = _native.library()
    batch = spec["batch_size"]
    args, outs, _keep = rollout_kernel_args(spec, cell, steps, noise, value_index=value_index,
                                            action_index=action_index, action_low=action_low, action_high=action_high)
    lib.rollout(*args)
    T, obs_size = int(steps), outs["obs"].shape[-1]
    out_batch = (*batch, T)

    def col(t):  # [n, k, T] -> batch + (T, 1)
        return t.reshape(*out_batch, 1)

    def vec(t):
        return t.reshape(*out_batch, t.shape[-1])

    output_size = cell.output_size
    false = torch.zeros(*out_batch, 1, dtype=torch.bool)
    terminated, truncated = col(outs["terminated"]).bool(), col(outs["truncated"]).bool()
    act = vec(outs["act"])
    root = {
        keys["observation"]: vec(outs["obs"]),
        ("truth", "theta"): col(outs["theta"]),
        ("truth", "theta_dot"): col(outs["theta_dot"]),
        keys["state"]: vec(outs["state"]),
        "is_init": col(outs["is_init"]).bool(),
        "step_count": col(outs["step_count"]),
        "episode_reward": col(outs["episode_reward"]),
        "done": false,
        "terminated": false.clone(),
        "truncated": false.clone(),
        keys["output"]: act[..., :output_size],
        keys["value"]: act[..., value_index : value_index + 1],
        keys["action"]: col(outs["action"]),
    }
    if keys.get("context") is not None:
        root[keys["context"]] = act[..., output_size:]
    if prediction_index is not None:
        root[keys["prediction"]] = act[..., prediction_index : prediction_index + obs_size]
    nxt = {
        keys["observation"]: vec(outs["next_obs"]),
        ("truth", "theta"): col(outs["next_theta"]),
        ("truth", "theta_dot"): col(outs["next_theta_dot"]),
        keys["state"]: vec(outs["next_state"]),
        "reward": col(outs["reward"]),
        "episode_reward": col(outs["next_episode_reward"]),
        "step_count": col(outs["next_step_count"]),
        "terminated": terminated,
        "truncated": truncated,
        "done": terminated | truncated,
        "is_init": false.clone(),
    }
    td = TensorDict(root, batch_size=out_batch)
    td.set("next", TensorDict(nxt, batch_size=out_batch))
    return td


def rollout_layout(module, head) -> tuple[dict, dict]:
    """The tensordict keys and output-unit indices :func:`native_rollout` takes, read from a
    ``CTRNNModule`` and its ``ActorCriticHead``: ``(keys, {"value_index", "action_index", "prediction_index"})``."""
    keys = {"observation": module.in_keys[0], "state": module.in_keys[1], "output": module.out_keys[0],
            "context": module.out_keys[1] if len(module.out_keys) == 3 else None,
            "prediction": head.prediction_key, "value": head.value_key, "action": head.action_key}
    unit = {key: first for key, (first, _) in head.indices.items()}
    return keys, {"value_index": unit[head.value_key], "action_index": unit[head.action_key],
                  "prediction_index": unit.get(head.prediction_key)}


def policy_rollout(env, policy, steps: int, *, break_when_any_done: bool = True):
    """``env.rollout(steps, policy)`` for one noise-free CTRNN policy, natively where the env allows it.

    ``policy`` is ``TensorDictSequential(CTRNNModule, ActorCriticHead)`` (as
    :func:`~ctrnn_torchrl.modules.load_policy` returns) and ``env`` an unbatched
    :func:`~ctrnn_torchrl.envs.make_swingup_env` with the module's primer. Like
    ``env.rollout``, it stops after the first done step unless
    ``break_when_any_done=False``. Falls back to ``env.rollout`` where the native
    kernels or the env do not allow the fast path.
    """
    spec = swingup_kernel_env(env) if _native.available() else None
    module, head = policy[0], policy[1]
    cell = getattr(module, "cell", None)
    if spec is None or spec["batch_size"] != () or cell is None or len(policy) != 2:
        return env.rollout(steps, policy, break_when_any_done=break_when_any_done)
    spec = {**spec, "batch_size": (1,)}
    keys, indices = rollout_layout(module, head)
    out = native_rollout(spec, cell, steps, torch.zeros(1, 1), action_low=head.low, action_high=head.high,
                         keys=keys, **indices)[0]
    if break_when_any_done:
        done = out.get(("next", "done")).squeeze(-1)
        if bool(done.any()):
            out = out[: int(done.nonzero()[0, 0]) + 1]
    return out
