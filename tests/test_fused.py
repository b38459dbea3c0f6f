"""The hand-written BPTT of the training path against autograd on the reference step loop."""
import pytest
import torch
from tensordict import TensorDict

from ctrnn_torchrl.modules import CTRNNCell
from tests.helpers import benchmark


def _cell(feedback=(1, 2), seed=0, **kw):
    torch.manual_seed(seed)
    return CTRNNCell(1, 4, 2, 3, feedback=feedback, **kw).double()


@pytest.mark.usefixtures("paths")  # and on the torch paths
@pytest.mark.parametrize("feedback", [(1, 2), (2, 0), ()])
def test_fused_matches_the_step_loop_values_and_gradients(feedback):
    cell = _cell(feedback, learn_tau=True)
    x = torch.rand(2, 7, 1, dtype=torch.float64, requires_grad=True)
    u = torch.rand(2, 5, dtype=torch.float64, requires_grad=True)
    is_init = torch.zeros(2, 7, 1, dtype=torch.bool)
    is_init[0, 3] = is_init[1, 0] = True
    ref = cell.scan_states(x, u, is_init)
    fused = cell.scan_states(x, u, is_init, fused=True)
    torch.testing.assert_close(fused, ref, atol=1e-12, rtol=0)
    inputs = [x, u, *cell.parameters()]
    g_ref = torch.autograd.grad(ref.sin().sum(), inputs)
    g_fused = torch.autograd.grad(fused.sin().sum(), inputs)
    for a, b in zip(g_ref, g_fused):
        torch.testing.assert_close(b, a, atol=1e-12, rtol=0)
    assert torch.autograd.gradcheck(lambda x, u: cell.scan_states(x, u, is_init, fused=True), (x, u))


@pytest.mark.usefixtures("paths")  # and on the torch paths
def test_fused_with_stacked_learners():
    cells = [_cell(seed=s) for s in range(3)]
    params = TensorDict.from_modules(*cells, as_module=True)
    x = torch.rand(3, 2, 6, 1, dtype=torch.float64)
    u = torch.zeros(3, 2, 5, dtype=torch.float64)
    leaves = [v for v in params.values(True, True) if v.requires_grad]
    with params.to_module(cells[0]):
        ref = cells[0].scan_states(x, u)
        g_ref = torch.autograd.grad(ref.pow(2).sum(), leaves)
        fused = cells[0].scan_states(x, u, fused=True)
        g_fused = torch.autograd.grad(fused.pow(2).sum(), leaves)
    torch.testing.assert_close(fused, ref, atol=1e-12, rtol=0)
    for a, b in zip(g_ref, g_fused):
        torch.testing.assert_close(b, a, atol=1e-12, rtol=0)


@pytest.mark.parametrize("extra", [{}, {"recompute_targets": False}, {"prediction_index": None}, {"td_lambda": 0.8},
                                   {"td_lambda": 1.0, "recompute_targets": False}])
def test_native_training_has_the_loss_modules_gradients(extra):
    """One kernel epoch with Adam's beta1 = 0 and lr = 0 leaves the gradient in exp_avg: compare with autograd."""
    from ctrnn_torchrl.objectives import CTRNNActorCriticLoss
    from ctrnn_torchrl.objectives.native_train import native_train_epochs

    torch.manual_seed(0)
    cells = [CTRNNCell(1, 5, 2, 3, feedback=(1, 2), tau=[5, 1, 1, 3, 3]).double() for _ in range(3)]
    params = TensorDict.from_modules(*cells, as_module=True)
    n, m, t = 3, 4, 30
    mask = torch.ones(n, m, t, dtype=torch.bool)
    mask[0, 1, 20:] = False  # a trial that ended early
    mask[1, 3] = False  # padding
    batch = TensorDict({
        "observation": torch.rand(n, m, t, 1, dtype=torch.float64), ("next", "observation"): torch.rand(n, m, t, 1, dtype=torch.float64),
        "action": torch.rand(n, m, t, 1, dtype=torch.float64) * 4 - 2, ("next", "reward"): torch.rand(n, m, t, 1, dtype=torch.float64),
        "state_value": torch.rand(n, m, t, 1, dtype=torch.float64), "mask": mask}, [n, m, t])
    kwargs = {k: v for k, v in extra.items() if k in ("prediction_index", "td_lambda")}
    loss = CTRNNActorCriticLoss(cells[0], phi=torch.tensor([20.0, 50.0, 80.0]), tau_value=torch.tensor([10.0, 5.0, 10.0]),
                                recompute_targets=extra.get("recompute_targets", True), action_coeff=3.0,
                                ensemble_params=params, **kwargs)
    out = loss(batch)
    total = out["loss_prediction"] + out["loss_value"] + out["loss_action"]
    names = ("w_in", "w_rec", "b_hidden", "w_out", "b_out")
    weights = [params.get(k) for k in names]
    expected = torch.autograd.grad(total, weights)
    optimizer = torch.optim.Adam(weights, lr=0.0, betas=(0.0, 0.999))
    with params.to_module(cells[0]):
        rate = cells[0].dt / cells[0].tau
        coef = [1.0 - rate, rate * cells[0].psi, -0.5 * rate * cells[0].psi]
    reported = native_train_epochs(loss, weights, [c.detach() for c in coef], batch, optimizer, 1)
    for w, g in zip(weights, expected):
        torch.testing.assert_close(optimizer.state[w]["exp_avg"], g, atol=1e-10, rtol=1e-8)
    for key in ("loss_prediction", "loss_value", "loss_action"):
        assert reported[key] == pytest.approx(float(out[key]), rel=1e-9, abs=1e-12)


def test_learners_in_simd_lanes_compute_what_they_compute_one_by_one():
    """The lane kernel (16 float32 learners side by side) is the scalar kernel's arithmetic, bit for bit."""
    import copy

    from ctrnn_torchrl.learners import BatchedLearners, LearnerConfig
    from ctrnn_torchrl.envs.native import cell_weights
    from ctrnn_torchrl.objectives.native_train import native_train_epochs

    learners = BatchedLearners(list(range(18)), LearnerConfig(epochs=2, train_trials=4, trials_per_update=2,
                                                              td_lambda=0.7))
    for _ in range(3):
        learners.update()
    batch = learners._training_batch()
    results = []
    for lanes in (True, False):
        params = copy.deepcopy(learners.params)
        weights = [params.get(k) for k in learners._WEIGHTS]
        optimizer = torch.optim.Adam(weights, lr=0.01)
        for w, w0 in zip(weights, [learners.params.get(k) for k in learners._WEIGHTS]):
            optimizer.state[w] = {k: v.clone() for k, v in learners.optimizer.state[w0].items()}
        with params.to_module(learners.module.cell):
            coef = cell_weights(learners.module.cell)[5:]
        losses = native_train_epochs(learners.loss, weights, coef, batch, optimizer, 5, lanes=lanes)
        results.append((weights, [optimizer.state[w]["exp_avg_sq"] for w in weights], losses))
    for a, b in zip(results[0][0] + results[0][1], results[1][0] + results[1][1]):
        assert torch.equal(a, b)
    (lanes, alone), (lanes_per, alone_per) = (results[0][2], results[1][2]), (
        results[0][2].pop("per_learner"), results[1][2].pop("per_learner"))
    assert lanes == alone
    assert all(torch.equal(lanes_per[k], alone_per[k]) for k in lanes_per) and lanes_per["loss_value"].shape == (18,)


def test_torch_compile_traces_the_native_scan_whole_and_equals_eager():
    """The fused scan's native kernels are torch.library custom ops with fake implementations: ``fullgraph=True``
    compiles a fused CTRNN, forward and backward, to eager's values."""
    from tensordict import TensorDict
    from torchrl.modules import set_recurrent_mode

    from ctrnn_torchrl import CTRNNModule
    from ctrnn_torchrl import _native

    if not _native.available():
        pytest.skip("the native kernels are not built")
    torch.manual_seed(0)
    module = CTRNNModule.gru_like(3, 8, in_key="observation", out_key="embed")
    init = torch.zeros(4, 12, 1, dtype=torch.bool)
    init[:, 0] = init[2, 7] = True
    td = TensorDict({"observation": torch.rand(4, 12, 3), "recurrent_state_ctrnn": torch.zeros(4, 12, 8),
                     "is_init": init}, [4, 12])

    def loss(data):
        with set_recurrent_mode(True):
            return module(data.clone())["embed"].pow(2).sum()

    eager = loss(td)
    eager_grads = torch.autograd.grad(eager, list(module.parameters()))
    compiled = torch.compile(loss, fullgraph=True)
    out = compiled(td)
    grads = torch.autograd.grad(out, list(module.parameters()))
    torch.testing.assert_close(out, eager)
    for a, b in zip(grads, eager_grads):
        torch.testing.assert_close(a, b)


def test_the_native_scan_takes_inputs_that_are_not_contiguous():
    """A slice of a replayed batch is a strided view: the custom ops take it as the autograd.Function did."""
    from ctrnn_torchrl import _native
    from ctrnn_torchrl.modules import CTRNNCell

    if not _native.available():
        pytest.skip("the native kernels are not built")
    torch.manual_seed(0)
    cell = CTRNNCell(2, 6, 0, 6, feedback=tuple(range(6)))
    x = torch.rand(3, 10, 4)[..., 1:3]  # not contiguous
    u = torch.zeros(3, 6)
    states = cell.scan_states(x, u, fused=True)
    reference = cell.scan_states(x.contiguous(), u, fused=False)
    torch.testing.assert_close(states, reference)
    (g,) = torch.autograd.grad(states.sum(), [cell.w_rec])
    (g_ref,) = torch.autograd.grad(reference.sum(), [cell.w_rec])
    torch.testing.assert_close(g, g_ref)


def test_the_module_benchmark_runs_to_its_budget_rows(monkeypatch, capsys):
    # its bare-kernel floor once kept only some of the buffers its structs point to alive: the kernels wrote into
    # freed memory and the script aborted on a corrupted heap
    monkeypatch.setattr("sys.argv", ["ctrnn_module.py", "--rounds", "1"])
    benchmark("ctrnn_module").main()
    out = capsys.readouterr().out
    assert "floor: the bare scan kernels" in out and all(f"[{c}, {s}]" in out for c, s in ((8, 32), (2, 128), (32, 8)))


def test_the_native_bptt_at_sizes_off_its_blocks_with_padding_and_stacked_learners():
    """The kernels' weight gradients are summed after the time loop in blocks of 4 x 8: sizes that are not
    multiples of them, two stacked learners, resets and inactive (padded) sequences, against autograd."""
    from ctrnn_torchrl import _native

    if not _native.available():
        pytest.skip("the native kernels are not built")
    torch.manual_seed(0)
    cells = [CTRNNCell(3, 11, 4, 6, feedback=(0, 2), tau=[2.0, 3, 4, 5, 6, 7, 8, 9, 2, 3]).double() for _ in range(2)]
    params = TensorDict.from_modules(*cells, as_module=True)
    x = torch.randn(2, 5, 13, 3, dtype=torch.float64, requires_grad=True)
    u = torch.randn(2, 5, 10, dtype=torch.float64, requires_grad=True)
    is_init = torch.rand(2, 5, 13, 1) < 0.15
    active = torch.tensor([[True, False, True, True, False], [True, True, False, True, True]])
    w_out, w_ctx = torch.randn(2, 5, 13, 6, dtype=torch.float64), torch.randn(2, 5, 13, 4, dtype=torch.float64)
    mask = active[..., None, None].double()
    leaves = [x, u] + [v for v in params.values(True, True) if v.requires_grad]
    grads = []
    with params.to_module(cells[0]):
        for fused in (False, True):
            out, ctx, _ = cells[0].scan(x, u, is_init, fused=fused, active=active if fused else None)
            grads.append(torch.autograd.grad(((out * w_out).sum(-1, True) * mask).sum()
                                             + ((ctx * w_ctx).sum(-1, True) * mask).sum(), leaves))
    for ref, native in zip(*grads):
        assert ref.abs().sum() > 0
        torch.testing.assert_close(native, ref, atol=1e-12, rtol=0)
