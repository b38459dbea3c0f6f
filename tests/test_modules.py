"""Tests of the CTRNN (Sec. 2.2, Eqs. 6-11): the cell and its TensorDict module."""
from __future__ import annotations

import doctest
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.envs import TensorDictPrimer
from torchrl.modules import set_recurrent_mode

import ctrnn_torchrl.modules.cell as cell_mod
import ctrnn_torchrl.modules.ctrnn as ctrnn_mod
from ctrnn_torchrl.modules import CTRNNCell, CTRNNModule

STATE = "recurrent_state_ctrnn"


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def paper_module(**kwargs) -> CTRNNModule:
    """The paper's net: 1 external input + V, U fed back, 10 hidden, 3 context, 3 outputs."""
    return CTRNNModule(1, 10, context_size=3, output_size=3, feedback=(1, 2), **kwargs)


def trials(batch, steps, *, resets=(), state=None, dtype=torch.float32) -> TensorDict:
    """Random inputs ``[*batch, steps]``; a trial starts at step 0 and at each ``(row, step)`` in ``resets``."""
    is_init = torch.zeros(*batch, steps, 1, dtype=torch.bool)
    is_init[..., 0, :] = True
    for row, step in resets:  # row: an index, or a tuple of indices
        is_init[(*row, step) if isinstance(row, tuple) else (row, step)] = True
    td = TensorDict({"observation": torch.rand(*batch, steps, 1, dtype=dtype), "is_init": is_init}, [*batch, steps])
    if state is not None:
        td[STATE] = state
    return td


def run_steps(module: CTRNNModule, td: TensorDict) -> TensorDict:
    """Runs ``td`` (time last) one step at a time, carrying ``("next", state)`` as a rollout does."""
    out, u = [], None
    for t in range(td.shape[-1]):
        step = td[..., t].clone()
        if u is not None:
            step[STATE] = u
        step = module(step)
        u = step["next", STATE]
        out.append(step.select("ctrnn_output", "ctrnn_context", ("next", STATE)))
    return torch.stack(out, -1)


# --------------------------------------------------------------------------- the cell


def test_cell_paper_sizes():
    cell = CTRNNCell(1, 10, 3, 3, feedback=(1, 2))
    assert cell.state_size == 6
    # 3 input units (theta, V, U) + 3 context units feed the 10 hidden units (Eq. 6).
    assert cell.w_in.shape == (1, 10) and cell.w_rec.shape == (2 + 3, 10)
    assert cell.w_out.shape == (10, 6) and cell.b_out.shape == (6,)
    assert torch.allclose(cell.tau, torch.full((6,), 5.0))
    assert not isinstance(cell.log_tau, torch.nn.Parameter)


def test_cell_sizes_configurable():
    cell = CTRNNCell(2, 7, 0, 4, feedback=(3,), tau=[1.0, 2.0, 3.0, 4.0])
    out, ctx, u = cell.scan(torch.rand(5, 9, 2), torch.zeros(5, 4))
    assert out.shape == (5, 9, 4) and ctx.shape == (5, 9, 0) and u.shape == (5, 4)
    assert torch.allclose(cell.tau, torch.tensor([1.0, 2.0, 3.0, 4.0]))


@pytest.mark.parametrize(
    "args, kwargs, match",
    [
        ((0, 10, 3, 3), {}, "input_size"),
        ((1, 0, 3, 3), {}, "hidden_size"),
        ((1, 10, -1, 3), {}, "context_size"),
        ((1, 10, 3, 0), {}, "output_size"),
        ((1.0, 10, 3, 3), {}, "input_size"),
        ((True, 10, 3, 3), {}, "input_size"),
        ((1, 10, 3, 3), {"tau": 0.0}, "tau"),
        ((1, 10, 3, 3), {"tau": -5.0}, "tau"),
        ((1, 10, 3, 3), {"tau": [5.0, 5.0, 5.0, 5.0, 5.0, -1.0]}, "tau"),
        ((1, 10, 3, 3), {"tau": float("nan")}, "tau"),
        ((1, 10, 3, 3), {"tau": [5.0, 5.0]}, "tau"),
        ((1, 10, 3, 3), {"feedback": (3,)}, "feedback"),
        ((1, 10, 3, 3), {"feedback": (1, 1)}, "feedback"),
        ((1, 10, 3, 3), {"psi": 0.0}, "psi"),
        ((1, 10, 3, 3), {"dt": 0.0}, "dt"),
    ],
)
def test_cell_invalid_arguments(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        CTRNNCell(*args, **kwargs)


def test_cell_no_context_ablation():
    cell = CTRNNCell(1, 10, 0, 3)
    out, ctx, _ = cell.scan(torch.rand(2, 4, 1), torch.zeros(2, 3))
    assert out.shape == (2, 4, 3) and ctx.shape == (2, 4, 0)


def test_cell_learn_tau_stays_positive_and_gets_gradients():
    cell = CTRNNCell(1, 10, 3, 3, tau=[1.5, 2.0, 3.0, 4.0, 5.0, 6.0], learn_tau=True)
    assert isinstance(cell.log_tau_excess, torch.nn.Parameter)
    torch.testing.assert_close(cell.tau, torch.tensor([1.5, 2.0, 3.0, 4.0, 5.0, 6.0]))
    out, ctx, _ = cell.scan(torch.rand(2, 8, 1), torch.zeros(2, 6))
    (out.sum() + ctx.sum()).backward()
    assert cell.log_tau_excess.grad is not None and bool(torch.all(cell.log_tau_excess.grad != 0))
    with torch.no_grad():
        cell.log_tau_excess -= 100.0  # any learnt value still maps to tau >= dt (a decay in [0, 1))
    assert bool(torch.all(cell.tau >= cell.dt))
    with pytest.raises(ValueError, match="above dt"):
        CTRNNCell(1, 10, 3, 3, tau=1.0, learn_tau=True)


def test_cell_scan_shape_errors():
    cell = CTRNNCell(1, 10, 3, 3)
    with pytest.raises(ValueError, match=r"input_size=1"):
        cell.scan(torch.rand(2, 5, 2), torch.zeros(2, 6))
    with pytest.raises(ValueError, match=r"\(2, 6\)"):
        cell.scan(torch.rand(2, 5, 1), torch.zeros(6))
    with pytest.raises(ValueError, match=r"is_init of shape \[\*E, \*B, T, 1\] = \(2, 5, 1\)"):
        cell.scan(torch.rand(2, 5, 1), torch.zeros(2, 6), torch.zeros(2, 5, dtype=torch.bool))


def _set_tiny_weights(cell: CTRNNCell) -> None:
    with torch.no_grad():
        cell.w_in.copy_(torch.tensor([[1.5]]))
        cell.w_rec.copy_(torch.tensor([[-2.0], [0.8]]))  # rows: fed-back output 0, context 0
        cell.b_hidden.copy_(torch.tensor([0.3]))
        cell.w_out.copy_(torch.tensor([[2.5, -1.2]]))  # columns: output 0, context 0
        cell.b_out.copy_(torch.tensor([-0.4, 0.6]))


def _tiny_by_hand(inputs, tau=(2.0, 4.0), psi=3.0):
    """Eqs. 6-11 with plain arithmetic for the tiny net of :func:`_set_tiny_weights`."""
    sig = lambda z: 1.0 / (1.0 + math.exp(-z))  # noqa: E731, Eq. 7
    u_o = u_c = 0.0  # reset: activation 0.5
    outs = []
    for i in inputs:
        o, c = sig(u_o), sig(u_c)
        h = sig(1.5 * i - 2.0 * o + 0.8 * c + 0.3)  # Eq. 6 (inputs: I, fed-back O; context C)
        y, z = sig(2.5 * h - 0.4), sig(-1.2 * h + 0.6)  # Eq. 8 (and y -> z for the context unit)
        u_o = (1 - 1 / tau[0]) * u_o + psi / tau[0] * (y - 0.5)  # Eq. 10, dt = 1
        u_c = (1 - 1 / tau[1]) * u_c + psi / tau[1] * (z - 0.5)
        outs.append((sig(u_o), sig(u_c), u_o, u_c))  # Eq. 11
    return outs


def test_cell_matches_eqs_6_to_11_by_hand():
    cell = CTRNNCell(1, 1, 1, 1, tau=[2.0, 4.0], psi=3.0, feedback=(0,)).double()
    _set_tiny_weights(cell)
    inputs = [0.2, 0.7, 0.1]
    out, ctx, u = cell.scan(torch.tensor(inputs, dtype=torch.float64).view(3, 1), torch.zeros(2, dtype=torch.float64))
    expected = _tiny_by_hand(inputs)
    torch.testing.assert_close(out.squeeze(-1), torch.tensor([e[0] for e in expected], dtype=torch.float64))
    torch.testing.assert_close(ctx.squeeze(-1), torch.tensor([e[1] for e in expected], dtype=torch.float64))
    torch.testing.assert_close(u, torch.tensor(expected[-1][2:], dtype=torch.float64))


def test_cell_stacked_ensemble_scan_equals_per_learner_scans():
    cells = [CTRNNCell(1, 10, 3, 3, feedback=(1, 2), tau=5.0 + i, learn_tau=True) for i in range(3)]
    params = TensorDict.from_modules(*cells, as_module=True)
    x = torch.rand(3, 4, 20, 1)
    u = torch.randn(3, 4, 6)
    is_init = torch.rand(3, 4, 20, 1) < 0.1
    with params.to_module(cells[0]):
        stacked = cells[0].scan(x, u, is_init)
        stacked_states = cells[0].scan_states(x, u, is_init)
    for i, cell in enumerate(cells):
        single = cell.scan(x[i], u[i], is_init[i])
        for a, b in zip(stacked, single):
            torch.testing.assert_close(a[i], b, rtol=0, atol=1e-6)
        torch.testing.assert_close(stacked_states[i], cell.scan_states(x[i], u[i], is_init[i]), rtol=0, atol=1e-6)
    # gradients reach every learner's stacked parameters
    with params.to_module(cells[0]):
        out, _, _ = cells[0].scan(x, u, is_init)
    out.sum().backward()
    assert params["w_rec"].grad.shape == (3, 5, 10) and bool(torch.all(params["w_rec"].grad.abs().sum((1, 2)) > 0))


def test_cell_gradcheck_float64():
    cell = CTRNNCell(1, 4, 2, 3, feedback=(1, 2), tau=[2.0, 3.0, 4.0, 5.0, 6.0], learn_tau=True).double()
    params = TensorDict.from_module(cell).apply(lambda p: p.detach().clone().requires_grad_())
    names = list(params.keys())
    x = torch.rand(2, 6, 1, dtype=torch.float64, requires_grad=True)
    u = (0.5 * torch.randn(2, 5, dtype=torch.float64)).requires_grad_()
    is_init = torch.zeros(2, 6, 1, dtype=torch.bool)
    is_init[1, 3] = True  # a reset inside the sequence

    def scan(x, u, *values):
        with TensorDict(dict(zip(names, values)), []).to_module(cell):
            return cell.scan(x, u, is_init)

    assert "log_tau_excess" in names and "psi" in names  # tau is learnt; psi (a buffer) is checked too
    assert torch.autograd.gradcheck(scan, (x, u, *params.values()))


# --------------------------------------------------------------------------- the module


def test_module_keys_and_shapes():
    module = paper_module()
    assert module.in_keys == ["observation", STATE, "is_init"]
    assert module.out_keys == ["ctrnn_output", "ctrnn_context", ("next", STATE)]
    td = module(trials((4,), 1)[..., 0])
    assert td["ctrnn_output"].shape == (4, 3) and td["ctrnn_context"].shape == (4, 3)
    assert td["next", STATE].shape == (4, 6)
    # any batch shape in step mode, including none
    td = module(trials((2, 3), 1)[..., 0])
    assert td["ctrnn_output"].shape == (2, 3, 3)
    td = module(trials((), 1)[0])
    assert td["ctrnn_output"].shape == (3,) and td["next", STATE].shape == (6,)


def test_module_custom_keys():
    module = CTRNNModule(
        1, 10, context_size=3, output_size=3, in_key=("agent", "obs"), out_key=("agent", "out"), context_key=None, recurrent_state="h"
    )
    assert module.in_keys == [("agent", "obs"), "h", "is_init"]
    assert module.out_keys == [("agent", "out"), ("next", "h")]
    td = TensorDict({("agent", "obs"): torch.rand(2, 1), "is_init": torch.ones(2, 1, dtype=torch.bool)}, [2])
    td = module(td)
    assert td["agent", "out"].shape == (2, 3) and "ctrnn_context" not in td.keys()
    module = CTRNNModule(1, 10, context_size=3, output_size=3, in_keys=["obs", "h"], out_keys=["o", "c", ("next", "h")])
    assert module.in_keys == ["obs", "h", "is_init"] and module.out_keys == ["o", "c", ("next", "h")]
    assert module.make_tensordict_primer().primers["h"].shape == (6,)


def test_module_outputs_are_eq_11_of_the_cell_by_hand():
    # (log tau is built in float32 before .double(): tau is 2 and 4 to ~1e-8)
    module = CTRNNModule(1, 1, context_size=1, output_size=1, tau=[2.0, 4.0], psi=3.0, feedback=(0,)).double()
    _set_tiny_weights(module.cell)
    inputs = [0.2, 0.7]
    expected = _tiny_by_hand(inputs)
    first = {"observation": torch.tensor([[inputs[0]]], dtype=torch.float64), "is_init": torch.ones(1, 1, dtype=torch.bool)}
    td = TensorDict(first, [1])
    td = module(td)  # O(1), C(1) from I(0) and the reset state
    assert td["ctrnn_output"].item() == pytest.approx(expected[0][0], abs=1e-8)
    assert td["ctrnn_context"].item() == pytest.approx(expected[0][1], abs=1e-8)
    td = TensorDict(
        {
            "observation": torch.tensor([[inputs[1]]], dtype=torch.float64),
            "is_init": torch.zeros(1, 1, dtype=torch.bool),
            STATE: td["next", STATE],
        },
        [1],
    )
    td = module(td)  # O(2), C(2): the state persisted across the step
    assert td["ctrnn_output"].item() == pytest.approx(expected[1][0], abs=1e-8)
    assert td["ctrnn_context"].item() == pytest.approx(expected[1][1], abs=1e-8)
    assert td["next", STATE].squeeze(0).tolist() == pytest.approx(list(expected[1][2:]), abs=1e-8)


def test_module_reset_restores_the_initial_state():
    module = paper_module()
    td = trials((3,), 10)
    stepped = run_steps(module, td)
    state = stepped["next", STATE]
    assert bool(torch.all(state[:, -1].abs() > 0))  # the state has moved away from the reset value
    # a reset step: whatever state comes in, the step starts from u = 0 (activation 0.5)
    step = td[:, 0].clone()
    step[STATE] = state[:, -1]
    step = module(step)
    first = module(td[:, 0].clone())  # the first step of a trial, no state key: zeros
    torch.testing.assert_close(step["ctrnn_output"], first["ctrnn_output"], rtol=0, atol=0)
    torch.testing.assert_close(step["next", STATE], first["next", STATE], rtol=0, atol=0)
    # ... and equals a step without reset from the zero state
    no_reset = td[:, 0].clone().set(STATE, torch.zeros(3, 6)).set("is_init", torch.zeros(3, 1, dtype=torch.bool))
    torch.testing.assert_close(module(no_reset)["ctrnn_output"], first["ctrnn_output"], rtol=0, atol=0)


@pytest.mark.usefixtures("paths")  # and on the torch paths
@pytest.mark.parametrize("batch", [(), (3,), (2, 2)])
def test_module_step_and_sequence_modes_agree(batch):
    module = paper_module()
    resets = [(1, 7), (1, 13), (0, 20)] if batch == (3,) else [((1, 0), 9)] if batch == (2, 2) else []
    td = trials(batch, 25, resets=resets, state=torch.randn(*batch, 25, 6))
    td["is_init"][..., 0, :] = False  # enter the sequence with the state of its first step
    stepped = run_steps(module, td.clone())
    assert not module.recurrent_mode
    with set_recurrent_mode(True):
        assert module.recurrent_mode
        seq = module(td.clone())
    for key in ("ctrnn_output", "ctrnn_context", ("next", STATE)):
        torch.testing.assert_close(seq[key], stepped[key], rtol=0, atol=1e-6)
    # the sequence entered with the given state, not zeros
    first = module(td[..., 0].clone())
    torch.testing.assert_close(seq["ctrnn_output"][..., 0, :], first["ctrnn_output"], rtol=0, atol=1e-6)
    zero = td[..., 0].clone().set("is_init", torch.ones(*batch, 1, dtype=torch.bool))
    assert (module(zero)["ctrnn_output"] - first["ctrnn_output"]).abs().max() > 1e-3


def test_module_sequence_reset_restarts_the_trial():
    module = paper_module()
    x = torch.rand(1, 8, 1)
    td = trials((2,), 16)
    td["observation"] = torch.cat([x, x], 1).expand(2, 16, 1).clone()
    td["is_init"][1, 8] = True  # row 1: a new trial with the same inputs at step 8
    with set_recurrent_mode(True):
        out = module(td)["ctrnn_output"]
    torch.testing.assert_close(out[1, 8:], out[1, :8], rtol=0, atol=1e-6)
    assert (out[0, 8:] - out[0, :8]).abs().max() > 1e-3  # row 0 carries its state on


def test_module_default_recurrent_mode():
    module = paper_module(default_recurrent_mode=True)
    assert module.recurrent_mode
    td = trials((2,), 5)
    assert module(td.clone())["ctrnn_output"].shape == (2, 5, 3)
    with set_recurrent_mode(False):
        assert not module.recurrent_mode
        assert module(td[:, 0].clone())["ctrnn_output"].shape == (2, 3)
    with pytest.raises(RuntimeError, match="set_recurrent_mode context manager"):
        module.recurrent_mode = False
    with pytest.raises(RuntimeError, match="removed"):
        module.set_recurrent_mode(True)
    with set_recurrent_mode(True), pytest.raises(ValueError, match="at least one batch dim"):
        module(trials((), 1)[0])


def test_module_sequence_mode_backward_reaches_every_parameter():
    module = paper_module(learn_tau=True)
    with set_recurrent_mode(True):
        td = module(trials((4,), 30, resets=[(2, 11)]))
    (td["ctrnn_output"].sum() + td["ctrnn_context"].sum()).backward()
    for name, p in module.named_parameters():
        assert p.grad is not None and bool(p.grad.abs().sum() > 0), name


def test_module_vmap_over_states():
    module = paper_module()
    x = torch.rand(1)
    states = torch.randn(5, 6)
    is_init = torch.tensor([[False], [True], [False], [True], [False]])

    def step(u, init):
        return module(TensorDict({"observation": x, STATE: u, "is_init": init}, []))["ctrnn_output"]

    out = torch.vmap(step)(states, is_init)
    ref = module(TensorDict({"observation": x.expand(5, 1), STATE: states, "is_init": is_init}, [5]))
    torch.testing.assert_close(out, ref["ctrnn_output"], rtol=0, atol=1e-6)
    # and over tensordicts, in both modes
    td = trials((5,), 7, resets=[(1, 3)], state=torch.randn(5, 7, 6))
    td["is_init"][0, 0] = False
    with set_recurrent_mode(True):
        out = torch.vmap(module, (0,))(td.clone())["ctrnn_output"]
        ref = module(td.clone())["ctrnn_output"]
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-6)


def test_module_stacked_ensemble_parameters():
    modules = [paper_module() for _ in range(3)]
    params = TensorDict.from_modules(*modules, as_module=True)
    td = trials((3, 4), 12, resets=[((0, 1), 5)])
    with params.to_module(modules[0]):
        with set_recurrent_mode(True):
            stacked = modules[0](td.clone())["ctrnn_output"]
        stepped = run_steps(modules[0], td.clone())["ctrnn_output"]  # a rollout of N batched learners
    torch.testing.assert_close(stepped, stacked, rtol=0, atol=1e-6)
    for i, module in enumerate(modules):
        with set_recurrent_mode(True):
            single = module(td[i].clone())["ctrnn_output"]
        torch.testing.assert_close(stacked[i], single, rtol=0, atol=1e-6)


def test_module_gradcheck_float64_sequence_mode():
    module = CTRNNModule(1, 4, context_size=2, output_size=3, feedback=(1, 2), learn_tau=True).double()
    td = trials((2,), 5, resets=[(0, 2)], dtype=torch.float64)
    params = TensorDict.from_module(module).apply(lambda p: p.detach().clone().requires_grad_())
    keys = list(params.keys(True, True))
    x = td["observation"].clone().requires_grad_()

    def run(x, *values):
        with TensorDict(dict(zip(keys, values))).to_module(module), set_recurrent_mode(True):
            out = module(td.clone().set("observation", x))
        return out["ctrnn_output"], out["ctrnn_context"], out["next", STATE]

    assert torch.autograd.gradcheck(run, (x, *params.values(True, True)))


def test_module_input_errors_name_the_key_and_shape():
    module = paper_module()
    td = TensorDict({"observation": torch.rand(4, 2), "is_init": torch.ones(4, 1, dtype=torch.bool)}, [4])
    with pytest.raises(ValueError, match=r"'observation' of shape batch \+ \(1,\) = \(4, 1\), got \(4, 2\)"):
        module(td)
    td["observation"] = torch.rand(4, 1, dtype=torch.float64)
    with pytest.raises(TypeError, match=r"'observation' of dtype torch.float32, got torch.float64"):
        module(td)
    td["observation"] = torch.rand(4, 1)
    td[STATE] = torch.zeros(4, 5)
    with pytest.raises(ValueError, match=rf"'{STATE}' of shape batch \+ \(6,\) = \(4, 6\), got \(4, 5\)"):
        module(td)
    del td[STATE]
    td["is_init"] = torch.ones(4, 1)
    with pytest.raises(TypeError, match=r"'is_init' of dtype torch.bool"):
        module(td)
    with pytest.raises(KeyError, match="observation"):
        module(TensorDict({"is_init": torch.ones(4, 1, dtype=torch.bool)}, [4]))


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"in_keys": ["observation"]}, ValueError, "in_keys"),
        ({"in_keys": ["observation", "h", "done"]}, ValueError, "in_keys"),
        ({"out_keys": ["out"]}, ValueError, "out_keys"),
        ({"in_keys": ["obs", "h"], "in_key": "x"}, ValueError, "either in_keys"),
        ({"out_keys": ["o", ("next", "h")], "context_key": None}, ValueError, "either out_keys"),
    ],
)
def test_module_invalid_keys(kwargs, error, match):
    with pytest.raises(error, match=match):
        CTRNNModule(1, 10, context_size=3, output_size=3, **kwargs)


def test_module_wraps_a_cell():
    cell = CTRNNCell(1, 10, 3, 3, feedback=(1, 2), tau=3.0)
    module = CTRNNModule(cell=cell)
    assert module.cell is cell
    with pytest.raises(ValueError, match="hidden_size"):
        CTRNNModule(hidden_size=10, cell=cell)
    with pytest.raises(ValueError, match="tau"):
        CTRNNModule(tau=2.0, cell=cell)
    with pytest.raises(TypeError, match="CTRNNCell"):
        CTRNNModule(cell=torch.nn.GRUCell(1, 10))
    with pytest.raises(ValueError, match="input_size"):
        CTRNNModule(0, 10, context_size=3, output_size=3)


def test_module_primer():
    module = paper_module()
    primer = module.make_tensordict_primer()
    assert isinstance(primer, TensorDictPrimer)
    assert primer.primers[STATE].shape == (6,) and primer.primers[STATE].dtype == torch.float32
    assert primer.default_value[STATE] == 0.0
    bad = CTRNNModule(1, 10, context_size=3, output_size=3, in_keys=["observation", "h"], out_keys=["o", ("next", "g")])
    with pytest.raises(RuntimeError, match="compatible names"):
        bad.make_tensordict_primer()


def test_collector_carries_the_state_across_steps_and_resets_it_per_trial():
    from torchrl.collectors import Collector

    from ctrnn_torchrl.envs import make_swingup_env

    ctrnn = CTRNNModule(1, 10, context_size=3, output_size=3, feedback=(1, 2))
    to_torque = TensorDictModule(lambda o: 4 * o[..., 2:3] - 2, in_keys=["ctrnn_output"], out_keys=["action"])
    policy = TensorDictSequential(ctrnn, to_torque)
    env = make_swingup_env().append_transform(ctrnn.make_tensordict_primer())
    collector = Collector(env, policy, frames_per_batch=240, total_frames=240)
    try:
        data = next(iter(collector))
    finally:
        collector.shutdown()
    assert data.shape == (240,)
    starts = data["is_init"].squeeze(-1).nonzero().flatten().tolist()
    assert starts == [0, 120]  # two 120-step trials
    state = data[STATE]
    context = torch.sigmoid(state[:, 3:])  # C(t), the context entering each step
    initial = torch.full((3,), 0.5)
    for start in starts:
        trial = slice(start, start + 120)
        # every trial enters with the initial context (u = 0, activation 0.5) ...
        torch.testing.assert_close(context[start], initial, rtol=0, atol=0)
        # ... which then moves away from it and is carried from step to step
        assert (context[trial][1:] - initial).abs().amax(-1).min() > 1e-4
        torch.testing.assert_close(state[trial][1:], data["next", STATE][trial][:-1], rtol=0, atol=0)
        torch.testing.assert_close(data["ctrnn_context"][trial][:-1], context[trial][1:], rtol=0, atol=1e-6)
    # the action is the U output mapped to the torque range, within [-2, 2] N m
    torch.testing.assert_close(data["action"], 4 * data["ctrnn_output"][..., 2:3] - 2)
    assert bool(torch.all(data["action"].abs() <= 2))
    # replaying the collected trials in recurrent mode (the training path) gives the same outputs
    with set_recurrent_mode(True):
        replay = ctrnn(data.exclude("ctrnn_output", "ctrnn_context", ("next", STATE)).clone())
        whole = ctrnn(data.reshape(2, 120).exclude("ctrnn_output", "ctrnn_context").clone())
    torch.testing.assert_close(replay["ctrnn_output"], data["ctrnn_output"], rtol=0, atol=1e-6)
    torch.testing.assert_close(whole["ctrnn_context"], data["ctrnn_context"].reshape(2, 120, 3), rtol=0, atol=1e-6)


@pytest.mark.parametrize("module", [ctrnn_mod, cell_mod])
def test_docstring_examples(module):
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0


@pytest.mark.usefixtures("paths")  # and on the torch paths
def test_trial_noise_draws_each_learners_trials_from_its_own_generator():
    from ctrnn_torchrl.modules import TrialOUNoise

    def gens():
        return [torch.Generator().manual_seed(s) for s in (0, 1)]

    noise = TrialOUNoise(50, (2, 3), correlation_steps=5.0)
    noise.resample(torch.tensor([0.1, 0.4]), gens())
    assert noise.noise.shape == (2, 3, 50)
    assert (noise.noise[0, 0] - noise.noise[0, 1]).abs().max() > 1e-3  # a learner's trials differ
    again = TrialOUNoise(50, (2, 3), correlation_steps=5.0)
    again.resample(torch.tensor([0.1, 0.4]), gens())
    torch.testing.assert_close(again.noise, noise.noise)  # repeatable from the seeds
    # learner 1's draws do not depend on learner 0's sigma
    other = TrialOUNoise(50, (2, 3), correlation_steps=5.0)
    other.resample(torch.tensor([0.3, 0.4]), gens())
    torch.testing.assert_close(other.noise[1], noise.noise[1])
    with pytest.raises(ValueError, match=r"one generator per entry of the first batch dim \(2"):
        noise.resample(0.1, gens()[:1])
    single = TrialOUNoise(50, ())
    single.resample(torch.tensor(0.2), gens()[:1])
    assert single.noise.shape == (50,)


def test_ctrnn_module_refuses_a_nan_observation_naming_the_key_and_index():
    from tensordict import TensorDict

    from ctrnn_torchrl.modules import CTRNNModule

    module = CTRNNModule(1, 4, context_size=2, output_size=3, feedback=(1, 2))
    obs = torch.rand(3, 1)
    obs[2, 0] = float("nan")
    td = TensorDict({"observation": obs, "is_init": torch.ones(3, 1, dtype=torch.bool)}, [3])
    with pytest.raises(ValueError, match=r"non-finite 'observation' at batch index \(2,\)"):
        module(td)


@pytest.mark.usefixtures("paths")  # and on the torch paths
def test_ctrnn_module_fused_matches_the_autograd_scan():
    """CTRNNModule(fused=True): the same outputs and gradients in recurrent mode, resets included."""
    torch.manual_seed(0)
    plain = CTRNNModule(2, 8, context_size=2, output_size=6, feedback=(0, 3), tau=[2.0, 3, 4, 5, 6, 7, 8, 9], learn_tau=True)
    fused = CTRNNModule(2, 8, context_size=2, output_size=6, feedback=(0, 3), tau=[2.0, 3, 4, 5, 6, 7, 8, 9], learn_tau=True, fused=True)
    fused.load_state_dict(plain.state_dict())
    is_init = torch.zeros(3, 40, 1, dtype=torch.bool)
    is_init[:, 0] = True
    is_init[1, 17] = True
    td = TensorDict({"observation": torch.randn(3, 40, 2), "is_init": is_init,
                     "recurrent_state_ctrnn": torch.randn(3, 40, 8)}, [3, 40])
    weights = torch.randn(3, 40, 6)
    with set_recurrent_mode(True):
        outs = [m(td.clone())["ctrnn_output"] for m in (plain, fused)]
    torch.testing.assert_close(outs[1], outs[0], atol=1e-6, rtol=0)
    for out in outs:
        (out * weights).sum().backward()
    for (name, p), q in zip(plain.named_parameters(), fused.parameters()):
        assert p.grad.abs().sum() > 0, name
        torch.testing.assert_close(q.grad, p.grad, atol=1e-5, rtol=1e-4, msg=name)


def test_a_centred_ctrnn_writes_its_activations_minus_a_half_and_runs_the_same_state():
    """CTRNNModule(centred=True): ``out_key`` is the plain module's minus 0.5 (zero-centred), the state the same."""
    torch.manual_seed(0)
    plain = CTRNNModule(input_size=2, hidden_size=6, out_key="embed", fused=True)
    centred = CTRNNModule(input_size=2, hidden_size=6, out_key="embed", fused=True, centred=True)
    centred.load_state_dict(plain.state_dict())
    is_init = torch.zeros(2, 9, 1, dtype=torch.bool)
    is_init[:, 0] = True
    td = TensorDict({"observation": torch.randn(2, 9, 2), "is_init": is_init}, [2, 9])
    with set_recurrent_mode(True):
        a, b = plain(td.clone()), centred(td.clone())
    torch.testing.assert_close(b["embed"], a["embed"] - 0.5)
    torch.testing.assert_close(b["next", "recurrent_state_ctrnn"], a["next", "recurrent_state_ctrnn"])
    assert (b["embed"] < 0).any() and (b["embed"] > 0).any()


# --------------------------------------------------------------------------- the GRU-style call


def test_the_paper_form_draws_the_parameters_it_always_drew():
    """``CTRNNModule(1, 10, context_size=3, output_size=3, feedback=(1, 2))``: the sizes, the feedback, the keys and the initial draws."""
    module = paper_module()
    cell = module.cell
    assert (cell.input_size, cell.hidden_size, cell.context_size, cell.output_size) == (1, 10, 3, 3)
    assert cell.feedback == (1, 2) and module.out_keys[1] == "ctrnn_context"
    assert CTRNNModule(1, 10, context_size=3, output_size=3).cell.feedback == ()  # four sizes: no feedback unless named
    torch.manual_seed(0)  # the draws, in their order: W_in, W_rec, b_H (1/sqrt(1 + 5)), W_out, b_out (1/sqrt(10))
    b_h, b_o = 1 / math.sqrt(6), 1 / math.sqrt(10)
    expected = [torch.empty(*shape).uniform_(-b, b) for shape, b in
                [((1, 10), b_h), ((5, 10), b_h), ((10,), b_h), ((10, 6), b_o), ((6,), b_o)]]
    for name, value in zip(["w_in", "w_rec", "b_hidden", "w_out", "b_out"], expected):
        assert torch.equal(getattr(cell, name), value), name
    assert cell.w_in.dtype == torch.float32 and cell.log_tau.dtype == torch.float32


def test_the_shipped_policy_still_gives_its_20_s_return():
    from ctrnn_torchrl import load_policy
    from ctrnn_torchrl.envs import make_swingup_env, swingup_env_kwargs

    policy = load_policy("swingup-seed13")
    env = make_swingup_env(max_steps=400, **swingup_env_kwargs(policy.metadata["config"]))
    env.append_transform(policy[0].make_tensordict_primer())
    assert round(float(env.rollout(400, policy)["next", "reward"].sum()), 4) == 353.6366


def test_the_gru_style_call_makes_a_memory_keyed_as_a_gru_module():
    from torchrl.modules import GRUModule

    module = CTRNNModule(input_size=3, hidden_size=16, in_key="observation", out_key="embed")
    gru = GRUModule(input_size=3, hidden_size=16, in_key="observation", out_key="embed")
    cell = module.cell
    # 16 leaky output units, no context, every output fed back through the hidden layer of 16
    assert (cell.input_size, cell.hidden_size, cell.context_size, cell.output_size) == (3, 16, 0, 16)
    assert cell.feedback == tuple(range(16)) and cell.w_rec.shape == (16, 16)
    # the keys of a GRUModule but the state's name; no context key
    assert module.in_keys == [k.replace("recurrent_state", STATE) for k in gru.in_keys]
    assert module.out_keys == ["embed", ("next", STATE)] and gru.out_keys == ["embed", ("next", "recurrent_state")]
    assert module.make_tensordict_primer().primers[STATE].shape == (16,)
    # the very net of the explicit memory form (the PPO recipe's), draw for draw
    torch.manual_seed(1)
    explicit = CTRNNModule(3, 16, context_size=0, output_size=16, feedback=range(16), context_key=None, out_key="embed")
    torch.manual_seed(1)
    gru_style = CTRNNModule(input_size=3, hidden_size=16, in_key="observation", out_key="embed")
    assert gru_style.out_keys == explicit.out_keys and gru_style.cell.feedback == explicit.cell.feedback
    for (name, a), b in zip(explicit.state_dict().items(), gru_style.state_dict().values()):
        assert torch.equal(a, b), name
    # one step, then the whole sequence in recurrent mode: the same outputs
    td = TensorDict({"observation": torch.rand(2, 5, 3), "is_init": torch.zeros(2, 5, 1, dtype=torch.bool)}, [2, 5])
    td["is_init"][:, 0] = True
    steps = []
    for t in range(5):
        step = td[:, t].clone()
        if t:
            step[STATE] = steps[-1]["next", STATE]
        steps.append(module(step))
    with set_recurrent_mode(True):
        seq = module(td.clone())
    torch.testing.assert_close(seq["embed"], torch.stack([s["embed"] for s in steps], 1), rtol=0, atol=1e-6)
    # in_keys/out_keys as GRUModule's docs write them; the partial forms
    module = CTRNNModule(input_size=3, hidden_size=16, in_keys=["observation", "rs"], out_keys=["embed", ("next", "rs")])
    assert module.in_keys == ["observation", "rs", "is_init"] and module.make_tensordict_primer().primers["rs"].shape == (16,)
    with_context = CTRNNModule(3, 16, context_size=4)
    assert with_context.cell.output_size == 16 and with_context.cell.feedback == tuple(range(16))
    assert with_context.out_keys[1] == "ctrnn_context"
    narrow = CTRNNModule(3, 16, output_size=8, feedback=())
    assert narrow.cell.output_size == 8 and narrow.cell.context_size == 0 and narrow.cell.feedback == ()


def test_device_and_dtype_are_honoured_by_the_parameters_and_the_primer():
    module = CTRNNModule(input_size=3, hidden_size=8, out_key="embed", dtype=torch.float64)
    tensors = dict(module.named_parameters()) | dict(module.named_buffers())
    assert tensors and all(t.dtype == torch.float64 for t in tensors.values()), {n: t.dtype for n, t in tensors.items()}
    spec = module.make_tensordict_primer().primers[STATE]
    assert spec.dtype == torch.float64
    td = TensorDict({"observation": torch.rand(4, 3, dtype=torch.float64), "is_init": torch.ones(4, 1, dtype=torch.bool)}, [4])
    assert module(td)["embed"].dtype == torch.float64
    # the device: "meta" stands for an accelerator (no data, but every tensor made there)
    meta = CTRNNModule(3, 8, device="meta", learn_tau=True)
    tensors = dict(meta.named_parameters()) | dict(meta.named_buffers())
    assert all(t.device.type == "meta" for t in tensors.values()), {n: t.device for n, t in tensors.items()}
    assert meta.make_tensordict_primer().primers[STATE].device == torch.device("meta")
    assert CTRNNModule(3, 8, device="cpu").cell.w_in.device == torch.device("cpu")


@pytest.mark.parametrize("kwargs, error, match", [
    ({"input_size": 3}, ValueError, "hidden_size must be an integer >= 1, got None"),
    ({"hidden_size": 8}, ValueError, "input_size must be an integer >= 1, got None"),
    ({"input_size": 3, "hidden_size": 8, "dtype": torch.int64}, ValueError, "dtype must be a floating torch.dtype"),
    ({"input_size": 3, "hidden_size": 8, "dtype": "float64"}, ValueError, "dtype must be a floating torch.dtype"),
    ({"input_size": 3, "hidden_size": 8, "device": "gpu0"}, ValueError, "device must name a torch device"),
    ({"input_size": 3, "hidden_size": 8, "out_key": None}, ValueError, "out_key must be a tensordict key"),
    ({"input_size": 3, "hidden_size": 8, "in_key": 3}, ValueError, "in_key must be a tensordict key"),
    ({"input_size": 3, "hidden_size": 8, "context_key": ["c"]}, ValueError, "context_key must be a tensordict key"),
    ({"input_size": 3, "hidden_size": 8, "feedback": 2}, ValueError, "feedback must be a sequence"),
    ({"input_size": 3, "hidden_size": 8, "feedback": [0.5]}, ValueError, r"feedback must be a sequence .*ints"),
    ({"input_size": 3, "hidden_size": 8, "feedback": [True]}, ValueError, r"feedback must be a sequence .*ints"),
    ({"input_size": 3, "hidden_size": 8, "output_size": 2, "feedback": [3]}, ValueError, r"feedback must list .*\[0, 2\)"),
    ({"input_size": 3, "hidden_size": 8, "out_keys": ["o", ("next", "h")], "context_key": "c"}, ValueError,
     "either out_keys"),
    ({"cell": CTRNNCell(1, 4, 0, 4), "dtype": torch.float64}, ValueError, "cannot be passed along with dtype"),
    ({"cell": CTRNNCell(1, 4, 0, 4), "feedback": (0,)}, ValueError, "cannot be passed along with feedback"),
])
def test_bad_constructor_input_is_an_error_naming_the_argument(kwargs, error, match):
    with pytest.raises(error, match=match):
        CTRNNModule(**kwargs)


def test_the_nan_guard_breaks_no_graph_under_torch_compile():
    module = CTRNNModule(1, 10, context_size=3, output_size=3, feedback=(1, 2))

    def step(obs, is_init):
        return module(TensorDict({"observation": obs, "is_init": is_init}, obs.shape[:1]))["ctrnn_output"]

    is_init = torch.ones(4, 1, dtype=torch.bool)
    explained = torch._dynamo.explain(step)(torch.rand(4, 1), is_init)
    from_guard = [b for b in explained.break_reasons
                  if any(f.name == "_check_finite" or "isfinite" in (f.line or "") for f in b.user_stack)]
    assert not from_guard, [b.reason for b in from_guard]
    assert explained.graph_break_count == 0, [b.reason for b in explained.break_reasons]
    # compiled, the guard still refuses a NaN: an in-graph assertion naming the key
    torch._dynamo.reset()
    compiled = torch.compile(step, backend="aot_eager", fullgraph=True)
    assert compiled(torch.rand(4, 1), is_init).shape == (4, 3)
    obs = torch.rand(4, 1)
    obs[1] = float("nan")
    with pytest.raises(RuntimeError, match="non-finite 'observation'"):
        compiled(obs, is_init)
    torch._dynamo.reset()


def test_ou_tanh_normal_sample_keeps_the_policys_marginal_and_correlates_it_in_time():
    from torchrl.envs import ExplorationType, set_exploration_type

    from ctrnn_torchrl.modules import OUTanhNormalSample

    c, n, steps = 5.0, 4000, 40
    sample = OUTanhNormalSample(-2.0, 2.0, correlation_steps=c)
    loc, scale = torch.full((n, 1), 0.3), torch.full((n, 1), 0.5)
    td = TensorDict({"loc": loc, "scale": scale, "ou_eps": torch.zeros(n, 1),
                     "is_init": torch.ones(n, 1, dtype=torch.bool)}, [n])
    eps, actions = [], []
    for t in range(steps):
        out = sample(td.clone())
        eps.append(out["next", "ou_eps"])
        actions.append(out["action"])
        td.set("ou_eps", out["next", "ou_eps"])
        td.set("is_init", torch.zeros(n, 1, dtype=torch.bool))
    eps, actions = torch.stack(eps), torch.stack(actions)
    torch.testing.assert_close(actions, 2.0 * torch.tanh(loc + scale * eps))  # the TanhNormal's map on [-2, 2]
    assert eps.std(1).sub(1).abs().max() < 0.08  # N(0, 1) at every step, the first included
    lag1 = (eps[1:] * eps[:-1]).mean()
    assert abs(lag1 - math.exp(-1 / c)) < 0.03  # correlated over c steps (white noise: 0)
    td.set("is_init", torch.ones(n, 1, dtype=torch.bool))
    fresh = sample(td.clone())["next", "ou_eps"]  # a trial's start forgets the last trial's noise
    assert abs((fresh * eps[-1]).mean()) < 0.06
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        kept = sample(td.clone().set("action", torch.zeros(n, 1)))
    assert (kept["action"] == 0).all() and ("next", "ou_eps") not in kept.keys(True)
    with pytest.raises(ValueError, match="correlation_steps"):
        OUTanhNormalSample(-2.0, 2.0, correlation_steps=0.0)
    with pytest.raises(ValueError, match="high > low"):
        OUTanhNormalSample(2.0, -2.0)


def test_after_hidden_size_every_argument_is_keyword_only_and_key_pairs_are_refused_as_a_grus():
    """``GRUModule(2, 64, 1)`` is one layer; ``CTRNNModule(2, 64, 1)`` would have been a context unit: refused."""
    with pytest.raises(TypeError):
        CTRNNModule(2, 64, 1)
    for kwargs in ({"in_key": "observation", "in_keys": ["observation", "h"]},
                   {"out_key": "embed", "out_keys": ["embed", ("next", "h")]},
                   {"recurrent_state": "h", "in_keys": ["observation", "h"]}):
        with pytest.raises(ValueError, match="not both"):
            CTRNNModule(2, 8, **kwargs)
    from torchrl.modules import GRUModule

    with pytest.raises(ValueError):
        GRUModule(2, 8, in_key="observation", in_keys=["observation", "h", "is_init"], out_key="o")


def test_gru_like_is_the_agents_memory():
    """``CTRNNModule.gru_like``: the registry's ``ctrnn`` core with centred features, the same weights for a seed."""
    from ctrnn_torchrl.modules.cores import make_core

    torch.manual_seed(0)
    memory = CTRNNModule.gru_like(3, 16, in_key="observation", out_key="actor_embed", recurrent_state="actor_state")
    torch.manual_seed(0)
    core = make_core("ctrnn", 3, 16, prefix="actor", settings={"centred": True})
    assert memory.in_keys == core.in_keys and memory.out_keys == core.out_keys
    for (name, a), (_, b) in zip(memory.state_dict().items(), core.state_dict().items()):
        assert torch.equal(a, b), name
    assert memory.centred and memory.fused and float(memory.cell.tau[0]) == 2.0 and float(memory.cell.psi[0]) == 4.0
    assert CTRNNModule(3, 16).centred is False and float(CTRNNModule(3, 16).cell.psi[0]) == 10.0  # the paper's
