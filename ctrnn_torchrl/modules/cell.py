"""The continuous-time recurrent network of Arie et al. (2007), Sec. 2.2 (Eqs. 6-11)."""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn

from .. import _native
from .fused import fused_scan_states, native_scan

__all__ = ["CTRNNCell"]


def _affine(b: torch.Tensor, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return x @ w + b


# One fused kernel per step for one network (addmm) or a stack of them (baddbmm).
_AFFINE = {0: torch.addmm, 1: torch.baddbmm}


def _factory_kwargs(device, dtype) -> dict:
    """``{"device", "dtype"}`` for the parameters' factories, checked (``ValueError`` naming the argument)."""
    if dtype is not None and not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise ValueError(f"dtype must be a floating torch.dtype (e.g. torch.float64), got {dtype!r}.")
    if device is not None:
        try:
            device = torch.device(device)
        except (RuntimeError, TypeError) as err:
            raise ValueError(f"device must name a torch device (e.g. 'cpu'), got {device!r}: {err}") from None
    return {"device": device, "dtype": dtype}


class CTRNNCell(nn.Module):
    """A Jordan-type CTRNN with leaky-integrator output and context units.

    One step maps the external input ``I(t)`` and the internal state ``u(t)``
    of the output and context units to ``u(t+1)``:

    * hidden units ``H(t) = sigmoid(W_in I(t) + W_rec R(t) + b_H)`` (Eq. 6), where
      ``R(t)`` are the recurrent inputs: the context activations
      ``C(t) = sigmoid(u_C(t))`` and, for the output units named in ``feedback``,
      the network's own previous outputs ``O(t) = sigmoid(u_O(t))`` (the paper's
      Jordan loop that feeds ``V`` and ``U`` back as inputs);
    * ``y(t) = sigmoid(W_out H(t) + b_y)`` for output and context units (Eq. 8);
    * ``u(t+1) = (1 - dt/tau) u(t) + (psi dt/tau) (y(t) - 0.5)`` (Eq. 10);
    * ``O(t+1) = sigmoid(u_O(t+1))``, ``C(t+1) = sigmoid(u_C(t+1))`` (Eq. 11).

    The state ``u`` holds the output units first, then the context units, and is
    zero (activation 0.5) at the start of every trial (Sec. 4).

    Args:
        input_size: number of external inputs (the paper's pendulum: 1, the angle).
            Fed-back outputs come on top: the paper's three input units are one
            external input plus ``feedback=(1, 2)`` (V and U).
        hidden_size: hidden units (paper: 10).
        context_size: context units (paper: 3).
        output_size: output units (paper: 3, ``[theta_hat, V, U]``).

    Keyword Args:
        tau: time constant of the output and context units, a number or one
            value per unit (``output_size + context_size``). Default 5 (Sec. 3).
        learn_tau: if ``True``, ``tau`` is learnt (the self-determined tau of
            the paper's Sec. 5) as ``tau = dt + exp(log_tau_excess)``, which keeps
            it above ``dt`` so that Eq. 10 stays a stable leak; it must start above ``dt``.
        psi: output gain ``psi`` of Eq. 9. Default 10 (docs/readings.md: >= 6 is needed for
            the outputs to span their range).
        dt: integration step of Eq. 10 (paper: 1).
        feedback: indices of the output units fed back as inputs (default none).
        device: where the parameters and buffers are made (default: torch's default device).
        dtype: their floating dtype (default: torch's default dtype). The paper's
            pendulum runs in float32; ``torch.float64`` for gradient checks.

    The parameters follow the ``x @ W`` layout (``W`` of shape ``[in, out]``) so
    that a stack of learners' parameters (``[N, in, out]``, e.g. from
    :meth:`tensordict.TensorDict.from_modules`) runs through the same code with
    plain batched matmuls: see :meth:`scan`.

    Examples:
        >>> import torch
        >>> cell = CTRNNCell(1, 10, 3, 3, feedback=(1, 2))
        >>> x = torch.rand(4, 120, 1)                      # 4 trials of 120 steps
        >>> out, ctx, u = cell.scan(x, torch.zeros(4, 6))
        >>> out.shape, ctx.shape, u.shape
        (torch.Size([4, 120, 3]), torch.Size([4, 120, 3]), torch.Size([4, 6]))
    """

    def __init__(
        self,
        input_size: int,
        hidden_size: int,
        context_size: int,
        output_size: int,
        *,
        tau: float | Sequence[float] | torch.Tensor = 5.0,
        learn_tau: bool = False,
        psi: float = 10.0,
        dt: float = 1.0,
        feedback: Sequence[int] = (),
        device: torch.device | str | int | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        factory = _factory_kwargs(device, dtype)
        for name, size, low in (
            ("input_size", input_size, 1),
            ("hidden_size", hidden_size, 1),
            ("context_size", context_size, 0),
            ("output_size", output_size, 1),
        ):
            if not isinstance(size, int) or isinstance(size, bool) or size < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {size!r}.")
        feedback = tuple(int(i) for i in feedback)
        if any(not 0 <= i < output_size for i in feedback) or len(set(feedback)) != len(feedback):
            raise ValueError(
                f"feedback must list distinct output indices in [0, {output_size}), got {feedback}."
            )
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a positive number, got {dt!r}.")
        if not (psi > 0 and math.isfinite(psi)):
            raise ValueError(f"psi must be a positive number, got {psi!r}.")
        self.input_size = input_size
        self.hidden_size = hidden_size
        self.context_size = context_size
        self.output_size = output_size
        self.feedback = feedback
        self.dt = float(dt)
        state_size = output_size + context_size
        tau = torch.as_tensor(tau, dtype=factory["dtype"] or torch.get_default_dtype()).flatten()
        if tau.numel() == 1:
            tau = tau.expand(state_size).clone()
        if tau.numel() != state_size:
            raise ValueError(
                f"tau must be a number or have output_size + context_size = {state_size} values, "
                f"got {tau.numel()}."
            )
        if not bool(torch.all(tau > 0)) or not bool(torch.all(torch.isfinite(tau))):
            raise ValueError(f"tau must be positive and finite, got {tau.tolist()}.")
        self.learn_tau = bool(learn_tau)
        if self.learn_tau:
            # tau = dt + exp(.) keeps the decay 1 - dt/tau of Eq. 10 in [0, 1): a learnt
            # tau below dt would make the leaky units oscillate and diverge.
            if not bool(torch.all(tau > dt)):
                raise ValueError(f"a learnt tau must start above dt={dt}, got {tau.tolist()}.")
            self.log_tau_excess = nn.Parameter((tau - dt).log().to(factory["device"] or tau.device))
        else:
            self.register_buffer("log_tau", tau.log().to(factory["device"] or tau.device))
        self.register_buffer("psi", torch.full((state_size,), float(psi), **factory))
        # Recurrent inputs: the fed-back outputs, then every context unit.
        rec_idx = list(feedback) + list(range(output_size, state_size))
        self._rec_idx = torch.tensor(rec_idx, dtype=torch.int64)
        contiguous = rec_idx == list(range(rec_idx[0], rec_idx[0] + len(rec_idx))) if rec_idx else True
        self._rec = slice(rec_idx[0], rec_idx[-1] + 1) if rec_idx and contiguous else rec_idx

        n_in = input_size + len(rec_idx)
        bound_h = 1.0 / math.sqrt(n_in)
        bound_o = 1.0 / math.sqrt(hidden_size)
        self.w_in = nn.Parameter(torch.empty(input_size, hidden_size, **factory).uniform_(-bound_h, bound_h))
        self.w_rec = nn.Parameter(torch.empty(len(rec_idx), hidden_size, **factory).uniform_(-bound_h, bound_h))
        self.b_hidden = nn.Parameter(torch.empty(hidden_size, **factory).uniform_(-bound_h, bound_h))
        self.w_out = nn.Parameter(torch.empty(hidden_size, state_size, **factory).uniform_(-bound_o, bound_o))
        self.b_out = nn.Parameter(torch.empty(state_size, **factory).uniform_(-bound_o, bound_o))

    @property
    def state_size(self) -> int:
        """Number of leaky units (outputs then context): the size of the state ``u``."""
        return self.output_size + self.context_size

    @property
    def tau(self) -> torch.Tensor:
        """The time constant of each output and context unit."""
        return self.dt + self.log_tau_excess.exp() if self.learn_tau else self.log_tau.exp()

    def scan(
        self,
        x: torch.Tensor,
        u: torch.Tensor,
        is_init: torch.Tensor | None = None,
        *,
        fused: bool = False,
        active: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Runs the network over a sequence (time on dim ``-2`` of ``x``).

        Args:
            x: external inputs ``[*E, *B, T, input_size]``.
            u: state entering the first step, ``[*E, *B, state_size]``.
            is_init: optional ``[*E, *B, T, 1]`` booleans; where true, the state
                entering that step is reset to zero (a new trial starts there).
            fused: use the hand-written BPTT (see :meth:`scan_states`).
            active: optional ``[*E, *B]`` booleans (with ``fused``): the sequences
                where false are skipped, their outputs zero (padding).

        ``*E`` are the ensemble dims of the parameters (none for one network;
        ``[N]`` for ``N`` stacked learners) and ``*B`` any batch dims.

        Returns:
            ``(outputs, context, u_last)``: the activations ``O(t+1)`` of the
            output units ``[*E, *B, T, output_size]`` and ``C(t+1)`` of the
            context units ``[*E, *B, T, context_size]`` after each step, and the
            state after the last step ``[*E, *B, state_size]``.
        """
        if fused and self._native_ok(x):
            states, act = self._native(x, u, is_init, active)
        else:
            states = self.scan_states(x, u, is_init, fused=fused)
            act = torch.sigmoid(states)  # Eq. 11
        return act[..., : self.output_size], act[..., self.output_size :], states[..., -1, :]

    def _native_ok(self, x: torch.Tensor) -> bool:
        """Whether the native kernels run this scan: they take one ensemble dim at most, on the CPU."""
        return (
            self.w_in.dim() <= 3 and x.device.type == "cpu" and x.dtype in (torch.float32, torch.float64)
            and all(p.dtype == x.dtype for p in (self.w_in, self.w_rec, self.w_out)) and _native.available()
            and (torch.compiler.is_compiling() or not torch._C._functorch.is_functorch_wrapped_tensor(x))
        )

    def _native(self, x, u, is_init, active) -> tuple[torch.Tensor, torch.Tensor]:
        """States and activations ``[*E, *B, T, S]`` by the native kernels (see :mod:`ctrnn_torchrl._native`)."""
        n_ens = self.w_in.dim() - 2
        self._check_scan_inputs(x, u, is_init, n_ens)
        ens, batch, steps = x.shape[:n_ens], x.shape[n_ens:-2], x.shape[-2]

        n = ens[0] if n_ens else 1

        def e(v):  # the parameters with one ensemble dim
            return v if n_ens else v.unsqueeze(0)

        xe = x.reshape(n, -1, steps, x.shape[-1])
        ue = u.reshape(n, xe.shape[1], -1)
        reset = None if is_init is None else is_init.reshape(n, xe.shape[1], steps).to(torch.uint8).contiguous()
        if active is not None:
            active = active.reshape(n, xe.shape[1]).to(torch.uint8).contiguous()
        rate = self.dt / self.tau  # [*E, S]
        decay, gain = 1.0 - rate, rate * self.psi
        offset = -0.5 * gain
        states, act = native_scan(
            xe, ue, e(self.w_in), e(self.w_rec), e(self.b_hidden), e(self.w_out), e(self.b_out),
            e(decay), e(gain), e(offset), reset, active, self._rec_idx,
        )
        shape = (*ens, *batch, steps, self.state_size)
        return states.reshape(shape), act.reshape(shape)

    def scan_states(
        self,
        x: torch.Tensor,
        u: torch.Tensor,
        is_init: torch.Tensor | None = None,
        *,
        fused: bool = False,
        active: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Like :meth:`scan`, but returns the state ``u(t+1)`` after every step, ``[*E, *B, T, state_size]``.

        ``fused=True`` (at most one ensemble dim) runs the recurrence as one
        autograd function with a hand-written BPTT: in the native kernels
        (:mod:`ctrnn_torchrl._native`) where they are built, else in
        :mod:`~ctrnn_torchrl.modules.fused`'s torch loop. The same values (to
        float rounding), many times cheaper to differentiate, but not for
        :func:`torch.vmap` or double backward.
        """
        if fused and self._native_ok(x):
            return self._native(x, u, is_init, active)[0]
        n_ens = self.w_in.dim() - 2
        self._check_scan_inputs(x, u, is_init, n_ens)
        ens = x.shape[:n_ens]
        batch = x.shape[n_ens:-2]
        steps = x.shape[-2]
        x = x.reshape(*ens, -1, x.shape[-1])  # [*E, B*T, in]
        u = u.reshape(*ens, -1, u.shape[-1])  # [*E, B, S]
        n_b = u.shape[-2]
        affine = _AFFINE.get(n_ens, _affine)
        # Eq. 6, the part that does not depend on the recurrence, for all steps at once.
        drive = affine(self.b_hidden.unsqueeze(-2), x, self.w_in).reshape(*ens, n_b, steps, -1)
        reset = None if is_init is None else is_init.reshape(*ens, n_b, steps, 1)
        # Eq. 10 as u(t+1) = offset + decay * u(t) + gain * y(t).
        rate = self.dt / self.tau.unsqueeze(-2)
        decay = 1.0 - rate
        gain = rate * self.psi.unsqueeze(-2)
        offset = -0.5 * gain
        w_rec, w_out, b_out = self.w_rec, self.w_out, self.b_out.unsqueeze(-2)
        rec = self._rec
        if fused and n_ens <= 1:
            def e(v):  # the fused function takes one ensemble dim
                return v if n_ens else v.unsqueeze(0)

            def time_first(v):  # [*E, B, T, k] -> [T, E, B, k]
                return e(v).movedim(-2, 0)

            states = fused_scan_states(
                time_first(drive), e(u), None if reset is None else time_first(reset),
                e(w_rec), e(w_out), e(b_out), e(decay), e(gain), e(offset), rec,
            )  # [T, E, B, S]
            states = states.movedim(0, -2)
            return (states if n_ens else states.squeeze(0)).reshape(*ens, *batch, steps, -1)
        drive = drive.unbind(-2)
        if reset is not None:
            reset = reset.unbind(-2)
        states = []
        for t in range(steps):
            if is_init is not None:
                u = u.masked_fill(reset[t], 0.0)
            hidden = torch.sigmoid(affine(drive[t], torch.sigmoid(u[..., rec]), w_rec))  # Eq. 6
            y = torch.sigmoid(affine(b_out, hidden, w_out))  # Eq. 8
            u = torch.addcmul(torch.addcmul(offset, decay, u), gain, y)  # Eq. 10
            states.append(u)
        return torch.stack(states, -2).reshape(*ens, *batch, steps, -1)

    def _check_scan_inputs(
        self, x: torch.Tensor, u: torch.Tensor, is_init: torch.Tensor | None, n_ens: int
    ) -> None:
        if x.dim() < n_ens + 2 or x.shape[-1] != self.input_size:
            raise ValueError(
                f"CTRNNCell.scan expects inputs x of shape [*E, *B, T, input_size={self.input_size}] "
                f"with {n_ens} ensemble dim(s), got {tuple(x.shape)}."
            )
        if u.shape != x.shape[:-2] + (self.state_size,):
            raise ValueError(
                f"CTRNNCell.scan expects the state u of shape [*E, *B, state_size] = "
                f"{tuple(x.shape[:-2]) + (self.state_size,)} for inputs x of shape {tuple(x.shape)}, "
                f"got {tuple(u.shape)}."
            )
        if is_init is not None and is_init.shape != x.shape[:-1] + (1,):
            raise ValueError(
                f"CTRNNCell.scan expects is_init of shape [*E, *B, T, 1] = {tuple(x.shape[:-1]) + (1,)}, "
                f"got {tuple(is_init.shape)}."
            )

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One step: ``x`` ``[*B, input_size]``, ``u`` ``[*B, state_size]`` -> ``(O(t+1), C(t+1), u(t+1))``."""
        out, ctx, u = self.scan(x.unsqueeze(-2), u)
        return out.squeeze(-2), ctx.squeeze(-2), u

    def extra_repr(self) -> str:
        return (
            f"input_size={self.input_size}, hidden_size={self.hidden_size}, "
            f"context_size={self.context_size}, output_size={self.output_size}, "
            f"feedback={self.feedback}, learn_tau={self.learn_tau}"
        )
