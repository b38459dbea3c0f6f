"""The CTRNN recurrence (Eqs. 6, 8, 10) with a hand-written BPTT, for the training path.

Autograd records about 15 nodes per step of the recurrence; for this tiny
network their bookkeeping, not arithmetic, sets the cost of BPTT. This
:class:`torch.autograd.Function` runs the forward loop without a graph, keeps
the per-step activations, and back-propagates through time in one loop of a
few batched ops per step, leaving every weight gradient to one vectorised
contraction over all steps. It is checked against autograd on the reference
loop (:meth:`CTRNNCell.scan_states`) by ``gradcheck`` in the tests.
"""
from __future__ import annotations

import torch

__all__ = ["fused_scan_states", "native_scan", "stable_sigmoid"]


class _FusedScan(torch.autograd.Function):
    """States ``u(t+1)`` of the leaky units over a sequence; all tensors carry one ensemble dim ``E``."""

    @staticmethod
    def forward(ctx, drive, u, reset, w_rec, w_out, b_out, decay, gain, offset, rec):
        # drive [T, E, B, H] (Eq. 6's input part), u [E, B, S], reset [T, E, B, 1] (bool) or None,
        # w_rec [E, R, H], w_out [E, H, S], b_out/decay/gain/offset [E, 1, S].
        recs, hids, ys, prevs, states = [], [], [], [], []
        for t in range(drive.shape[0]):
            if reset is not None:
                u = u.masked_fill(reset[t], 0.0)
            r = torch.sigmoid(u[..., rec])
            h = torch.sigmoid(torch.baddbmm(drive[t], r, w_rec))  # Eq. 6
            y = torch.sigmoid(torch.baddbmm(b_out, h, w_out))  # Eq. 8
            prevs.append(u)
            u = torch.addcmul(torch.addcmul(offset, decay, u), gain, y)  # Eq. 10
            recs.append(r)
            hids.append(h)
            ys.append(y)
            states.append(u)
        r, h, y, prev = (torch.stack(v) for v in (recs, hids, ys, prevs))
        ctx.save_for_backward(r, h, y, prev, reset if reset is not None else torch.empty(0), w_rec, w_out, decay, gain)
        ctx.rec = rec
        ctx.has_reset = reset is not None
        return torch.stack(states)

    @staticmethod
    def backward(ctx, grad_states):
        r, h, y, prev, reset, w_rec, w_out, decay, gain = ctx.saved_tensors
        rec = ctx.rec
        # Local derivatives of the three sigmoids, for all steps at once.
        dy = gain * y * (1 - y)
        dh = h * (1 - h)
        dr = r * (1 - r)
        w_out_t, w_rec_t = w_out.transpose(-1, -2), w_rec.transpose(-1, -2)
        g_u = torch.zeros_like(prev[0])
        g_states, g_hidden = [None] * len(prev), [None] * len(prev)
        for t in range(len(prev) - 1, -1, -1):
            g = g_u + grad_states[t]  # dL/du(t+1)
            g_h = torch.bmm(g * dy[t], w_out_t) * dh[t]  # through Eq. 10, 8 and the hidden sigmoid
            g_u = g * decay
            g_u[..., rec] += torch.bmm(g_h, w_rec_t) * dr[t]  # the recurrent inputs of Eq. 6
            if ctx.has_reset:
                g_u = g_u.masked_fill(reset[t], 0.0)
            g_states[t], g_hidden[t] = g, g_h
        g_all, g_h_all = torch.stack(g_states), torch.stack(g_hidden)  # [T, E, B, S], [T, E, B, H]
        g_y = g_all * dy
        sum_tb = (0, 2)
        return (
            g_h_all,
            g_u,
            None,
            torch.einsum("tebr,tebh->erh", r, g_h_all),
            torch.einsum("tebh,tebs->ehs", h, g_y),
            g_y.sum(sum_tb).unsqueeze(-2),
            (g_all * prev).sum(sum_tb).unsqueeze(-2),
            (g_all * y).sum(sum_tb).unsqueeze(-2),
            g_all.sum(sum_tb).unsqueeze(-2),
            None,
        )


def fused_scan_states(
    drive: torch.Tensor,
    u: torch.Tensor,
    reset: torch.Tensor | None,
    w_rec: torch.Tensor,
    w_out: torch.Tensor,
    b_out: torch.Tensor,
    decay: torch.Tensor,
    gain: torch.Tensor,
    offset: torch.Tensor,
    rec,
) -> torch.Tensor:
    """States after each step ``[T, E, B, S]``; see :class:`_FusedScan` for the shapes."""
    return _FusedScan.apply(drive, u, reset, w_rec, w_out, b_out, decay, gain, offset, rec)


class _NativeScan(torch.autograd.Function):
    """The recurrence and its BPTT in the native kernels (:mod:`ctrnn_torchrl._native`): states and activations.

    Shapes: ``x [E, B, T, I]``, ``u0 [E, B, S]``, weights ``w_in [E, I, H]``,
    ``w_rec [E, R, H]``, ``b_h [E, H]``, ``w_out [E, H, S]``, ``b_out, decay,
    gain, offset [E, S]``; ``reset [E, B, T]`` and ``active [E, B]`` are uint8
    or ``None``. Returns ``(states, act)``, each ``[E, B, T, S]``.
    """

    @staticmethod
    def forward(ctx, x, u0, w_in, w_rec, b_h, w_out, b_out, decay, gain, offset, reset, active, rec):
        from .. import _native

        E, B, T, I = x.shape
        S = w_out.shape[-1]
        shape = _native.Shape(E, B, T, I, w_in.shape[-1], S, rec.numel(), _native.ptr(rec))
        params = [t.contiguous() for t in (w_in, w_rec, b_h, w_out, b_out, decay, gain, offset)]
        x, u0 = x.contiguous(), u0.contiguous()
        new = x.new_empty
        states, act = new(E, B, T, S), new(E, B, T, S)
        # what BPTT reads of each step: the recurrent inputs, the hidden units, y, the state entering it
        saved = new(E, B, T, rec.numel()), new(E, B, T, w_in.shape[-1]), new(E, B, T, S), new(E, B, T, S)
        scan = _native.Scan(*map(_native.ptr, (x, u0, reset, active, states, act, *saved)))
        _native.kernel("scan_forward", x.dtype)(shape, _native.net(params), scan)
        ctx.save_for_backward(x, act, *saved, *params)
        ctx.extra = (reset, active, rec, shape)
        return states, act

    @staticmethod
    def backward(ctx, g_states, g_act):
        from .. import _native

        x, act, *saved_and_params = ctx.saved_tensors
        saved, params = saved_and_params[:4], saved_and_params[4:]
        reset, active, rec, shape = ctx.extra
        E, B, T, I = x.shape
        g_x = x.new_empty(E, B, T, I) if ctx.needs_input_grad[0] else None
        grads = [g_x, x.new_empty(E, B, act.shape[-1])] + [torch.empty_like(p) for p in params]
        g_states = None if g_states is None else g_states.contiguous()
        g_act = None if g_act is None else g_act.contiguous()
        scan = _native.Scan(*map(_native.ptr, (x, None, reset, active, None, act, *saved, g_states, g_act, *grads[:2])),
                            grad=_native.net(grads[2:]))
        _native.kernel("scan_backward", x.dtype)(shape, _native.net(params), scan)
        return (*grads, None, None, None)


def native_scan(x, u0, w_in, w_rec, b_h, w_out, b_out, decay, gain, offset, reset, active, rec):
    """``(states, act)`` ``[E, B, T, S]`` by the native kernels; see :class:`_NativeScan` for the shapes."""
    return _NativeScan.apply(x, u0, w_in, w_rec, b_h, w_out, b_out, decay, gain, offset, reset, active, rec)


def stable_sigmoid(x: torch.Tensor) -> torch.Tensor:
    """``torch.sigmoid`` computed by the same code for every element (no gradient), where the native kernels are.

    ``torch.sigmoid`` computes the tail of a tensor with scalar code and the
    rest with vector code, which round differently: an element's value then
    depends on its place in the tensor, i.e. on what else shares the batch.
    """
    from .. import _native

    lib = _native.library()
    if lib is None or x.device.type != "cpu" or x.dtype not in (torch.float32, torch.float64):
        return torch.sigmoid(x)
    x = x.detach().contiguous()
    out = torch.empty_like(x)
    fn = lib.sigmoid_f64 if x.dtype == torch.float64 else lib.sigmoid_f32
    fn(x.numel(), _native.ptr(x), _native.ptr(out))
    return out
