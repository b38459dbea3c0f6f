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


def _shape(x, w_in, w_out, rec):
    from .. import _native

    E, B, T, I = x.shape
    return _native.Shape(E, B, T, I, w_in.shape[-1], w_out.shape[-1], rec.numel(), _native.ptr(rec))


# The recurrence and its BPTT in the native kernels (:mod:`ctrnn_torchrl._native`), as two torch.library custom
# ops with fake (meta) implementations and an autograd formula: torch.compile traces them into its graph
# (fullgraph=True) instead of breaking it at a ctypes call. Shapes: x [E, B, T, I], u0 [E, B, S], weights
# w_in [E, I, H], w_rec [E, R, H], b_h [E, H], w_out [E, H, S], b_out, decay, gain, offset [E, S]; reset [E, B, T]
# and active [E, B] uint8 or None. The forward returns the states and activations [E, B, T, S] and what BPTT
# reads of each step (the recurrent inputs, the hidden units, y, the state entering it).


@torch.library.custom_op("ctrnn_torchrl::scan_forward", mutates_args=())
def _scan_forward(x: torch.Tensor, u0: torch.Tensor, w_in: torch.Tensor, w_rec: torch.Tensor, b_h: torch.Tensor,
                  w_out: torch.Tensor, b_out: torch.Tensor, decay: torch.Tensor, gain: torch.Tensor,
                  offset: torch.Tensor, reset: torch.Tensor | None, active: torch.Tensor | None, rec: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    from .. import _native

    E, B, T, _ = x.shape
    S, H = w_out.shape[-1], w_in.shape[-1]
    params = [t.contiguous() for t in (w_in, w_rec, b_h, w_out, b_out, decay, gain, offset)]
    x, u0 = x.contiguous(), u0.contiguous()
    new = x.new_empty
    states, act = new(E, B, T, S), new(E, B, T, S)
    saved = new(E, B, T, rec.numel()), new(E, B, T, H), new(E, B, T, S), new(E, B, T, S)
    scan = _native.Scan(*map(_native.ptr, (x, u0, reset, active, states, act, *saved)))
    _native.kernel("scan_forward", x.dtype)(_shape(x, w_in, w_out, rec), _native.net(params), scan)
    return states, act, *saved


@_scan_forward.register_fake
def _(x, u0, w_in, w_rec, b_h, w_out, b_out, decay, gain, offset, reset, active, rec):
    E, B, T, _ = x.shape
    S, H = w_out.shape[-1], w_in.shape[-1]
    new = x.new_empty
    return new(E, B, T, S), new(E, B, T, S), new(E, B, T, rec.shape[0]), new(E, B, T, H), new(E, B, T, S), \
        new(E, B, T, S)


@torch.library.custom_op("ctrnn_torchrl::scan_backward", mutates_args=())
def _scan_backward(x: torch.Tensor, act: torch.Tensor, r: torch.Tensor, h: torch.Tensor, y: torch.Tensor,
                   prev: torch.Tensor, w_in: torch.Tensor, w_rec: torch.Tensor, b_h: torch.Tensor, w_out: torch.Tensor,
                   b_out: torch.Tensor, decay: torch.Tensor, gain: torch.Tensor, offset: torch.Tensor,
                   reset: torch.Tensor | None, active: torch.Tensor | None, rec: torch.Tensor, g_states: torch.Tensor,
                   g_act: torch.Tensor) -> list[torch.Tensor]:
    from .. import _native

    params = [t.contiguous() for t in (w_in, w_rec, b_h, w_out, b_out, decay, gain, offset)]
    # every tensor the kernels read held by a name until they ran (a pointer to a temporary would dangle)
    x, act, r, h, y, prev, g_states, g_act = (t.contiguous() for t in (x, act, r, h, y, prev, g_states, g_act))
    E, B, T, I = x.shape
    grads = [x.new_empty(E, B, T, I), x.new_empty(E, B, act.shape[-1])] + [torch.empty_like(p) for p in params]
    scan = _native.Scan(*map(_native.ptr, (x, None, reset, active, None, act, r, h, y, prev, g_states, g_act,
                                           *grads[:2])), grad=_native.net(grads[2:]))
    _native.kernel("scan_backward", x.dtype)(_shape(x, w_in, w_out, rec), _native.net(params), scan)
    return grads


@_scan_backward.register_fake
def _(x, act, r, h, y, prev, w_in, w_rec, b_h, w_out, b_out, decay, gain, offset, reset, active, rec, g_states, g_act):
    E, B, T, I = x.shape
    params = (w_in, w_rec, b_h, w_out, b_out, decay, gain, offset)
    return [x.new_empty(E, B, T, I), x.new_empty(E, B, act.shape[-1])] + [torch.empty_like(p) for p in params]


def _scan_setup(ctx, inputs, output):
    x, u0, w_in, w_rec, b_h, w_out, b_out, decay, gain, offset, reset, active, rec = inputs
    states, act, r, h, y, prev = output
    ctx.save_for_backward(x, act, r, h, y, prev, w_in, w_rec, b_h, w_out, b_out, decay, gain, offset)
    ctx.extra = (reset, active, rec)


def _scan_grad(ctx, g_states, g_act, *unused):
    x, act, r, h, y, prev, *params = ctx.saved_tensors
    reset, active, rec = ctx.extra
    g_states = torch.zeros_like(act) if g_states is None else g_states
    g_act = torch.zeros_like(act) if g_act is None else g_act
    g_x, g_u0, *g_params = _scan_backward(x, act, r, h, y, prev, *params, reset, active, rec, g_states, g_act)
    return (g_x, g_u0, *g_params, None, None, None)


_scan_forward.register_autograd(_scan_grad, setup_context=_scan_setup)


def native_scan(x, u0, w_in, w_rec, b_h, w_out, b_out, decay, gain, offset, reset, active, rec):
    """``(states, act)`` ``[E, B, T, S]`` by the native kernels, a custom op ``torch.compile`` traces (shapes above)."""
    states, act, *_ = _scan_forward(x, u0, w_in, w_rec, b_h, w_out, b_out, decay, gain, offset, reset, active, rec)
    return states, act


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
