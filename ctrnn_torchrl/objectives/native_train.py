"""All the epochs of one update of :class:`CTRNNActorCriticLoss` + :class:`torch.optim.Adam`, in one native call.

For a 16-unit network, an epoch of the loss module and the optimizer is a few
hundred small torch ops (about 2 ms of dispatch) around a few microseconds of
arithmetic per trial. :func:`native_train_epochs` runs the same epochs in the
native kernels (:mod:`ctrnn_torchrl._native`, ``train_epochs``): per learner,
the forward scan over its trials, the TD error (Eq. 5), the value target
(Eq. 12), the gate of Eq. 13, the gradients of the three mean losses, BPTT and Adam's
update, in float32 or float64. It is the loss module's arithmetic, checked
against it (``tests/test_fused.py``: the gradients of the loss module by
autograd and of the kernel agree to 1e-10 in float64), and every learner is
computed alone, in order: its numbers do not depend on its batch-mates.
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase

from .. import _native
from .actor_critic import CTRNNActorCriticLoss

__all__ = ["native_train_epochs"]


def native_train_epochs(
    loss: CTRNNActorCriticLoss,
    params: Sequence[torch.Tensor],
    coef: Sequence[torch.Tensor],
    batch: TensorDictBase,
    optimizer: torch.optim.Adam,
    epochs: int,
    *,
    lanes: bool = True,
) -> dict:
    """``epochs`` steps of ``optimizer`` on ``loss(batch)``, in place, for stacked learners ``[N, ...]``.

    Args:
        loss: the loss module (its coefficients, indices, keys, ``phi``,
            ``tau_value``, ``recompute_targets``).
        params: the five stacked weights ``w_in, w_rec, b_hidden, w_out, b_out``
            (``[N, ...]``, contiguous; updated in place), the optimizer's parameters.
        coef: the leak coefficients of Eq. 10, ``decay, gain, offset`` (``[N, S]``).
        batch: the trials ``[N, M, T]`` with the loss's keys and ``"mask"``.
        optimizer: a plain :class:`torch.optim.Adam` over ``params`` (its state and
            step count are read and updated; ``lr`` is the group's current one).
        epochs: the number of Adam steps.
        lanes: run float32 learners 16 at a time in SIMD lanes (default) rather
            than one by one; the results are the same bit for bit.

    Returns:
        the last epoch's losses as the loss module reports them (before that step), and under
        ``"per_learner"`` the three loss terms of each learner (``[N]`` tensors).
    """
    lib = _native.library()
    if lib is None:
        raise RuntimeError("the native kernels are not built.")
    cell = loss.cell
    keys = loss.tensor_keys
    dtype = params[0].dtype
    state = optimizer.state
    for p in params:
        if p not in state or "exp_avg" not in state[p]:
            state[p] = {"step": torch.tensor(0.0), "exp_avg": torch.zeros_like(p), "exp_avg_sq": torch.zeros_like(p)}
    group = optimizer.param_groups[0]
    mask = batch.get(keys.mask).reshape(batch.batch_size)
    n, m, t = mask.shape

    def real(value):  # the kernel's float type, contiguous
        return value.to(dtype).contiguous()

    def per(value):  # a number, or one per learner: [N]
        return torch.as_tensor(value, dtype=dtype).reshape(-1).expand(n).contiguous()

    obs, next_obs = real(batch.get(keys.observation)), real(batch.get(("next", keys.observation)))
    u_real = real((batch.get(keys.action).squeeze(-1) - loss.action_low) / (loss.action_high - loss.action_low))
    arrays = {
        "phi": per(loss.phi), "tau_value": per(loss.tau_value), "obs": obs, "next_obs": next_obs, "u_real": u_real,
        "reward": real(batch.get(("next", keys.reward)).squeeze(-1)), "mask": mask.to(torch.uint8).contiguous(),
        "value0": None if loss.recompute_targets else real(batch.get(keys.value).squeeze(-1)),
        "out": torch.zeros(n, 6, dtype=torch.float64),
    }
    train = _native.Train(
        epochs=epochs, predicted=next_obs.shape[-1], prediction_unit=-1 if loss.prediction_index is None else
        loss.prediction_index, value_unit=loss.value_index, action_unit=loss.action_index,
        prediction_coeff=loss.prediction_coeff, value_coeff=loss.value_coeff, action_coeff=loss.action_coeff,
        dt=loss.dt, td_lambda=loss.td_lambda, moment1=_native.net([state[p]["exp_avg"] for p in params]),
        moment2=_native.net([state[p]["exp_avg_sq"] for p in params]), lr=group["lr"], beta1=group["betas"][0],
        beta2=group["betas"][1], eps=group["eps"], step0=float(state[params[0]]["step"]),
        **{name: _native.ptr(value) for name, value in arrays.items()},
    )
    shape = _native.Shape(n, m, t, obs.shape[-1], cell.hidden_size, cell.state_size, len(cell._rec_idx),
                          _native.ptr(cell._rec_idx))
    weights = [p.data for p in params] + [real(c) for c in coef]  # held while the kernel runs
    # float32 learners side by side in SIMD lanes (the same arithmetic as one by one, bit for bit)
    width = lib.train_lanes if dtype == torch.float32 and n > 1 and lanes else 1
    with torch.no_grad():
        _native.kernel("train_epochs", dtype)(shape, _native.net(weights), train, width)
        for p in params:
            state[p]["step"] += epochs
    optimizer._opt_called = True  # an optimizer step happened (what an lr scheduler checks)
    out = arrays["out"]
    steps = out[:, 4].sum().clamp_min(1.0)
    per = {"loss_prediction": loss.prediction_coeff * out[:, 0] if loss.prediction_index is not None
           else torch.zeros(n, dtype=torch.float64),
           "loss_value": loss.value_coeff * out[:, 1], "loss_action": loss.action_coeff * out[:, 2]}
    return {
        "per_learner": per,
        "loss_prediction": float(loss.prediction_coeff * out[:, 0].sum()) if loss.prediction_index is not None else 0.0,
        "loss_value": float(loss.value_coeff * out[:, 1].sum()),
        "loss_action": float(loss.action_coeff * out[:, 2].sum()),
        "td_error": float(out[:, 3].sum() / steps),
        "value_max": float(out[:, 5].max()),
    }
