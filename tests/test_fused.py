"""The hand-written BPTT of the training path against autograd on the reference step loop."""
import pytest
import torch
from tensordict import TensorDict

from ctrnn_torchrl.modules import CTRNNCell


def _cell(feedback=(1, 2), seed=0, **kw):
    torch.manual_seed(seed)
    return CTRNNCell(1, 4, 2, 3, feedback=feedback, **kw).double()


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
