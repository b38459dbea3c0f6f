"""The torch paths in the suite: a test run with the ``paths`` fixture runs twice, the second time marked
``torch_paths`` with ``CTRNN_TORCHRL_NATIVE=0``: the paths a CUDA tensor or a machine without a C compiler
takes (``_FusedScan``, the cell's loop, the loss module and ``torch.optim.Adam``, ``env.rollout``, NumPy's
pendulum), which the native kernels replace wherever they are built. ``pytest -m torch_paths`` runs them alone."""
import warnings

import pytest

from ctrnn_torchrl import _native


@pytest.fixture(params=["native", pytest.param("torch", marks=pytest.mark.torch_paths)])
def paths(request) -> str:
    """``"native"``, then ``"torch"`` (native kernels off)."""
    return request.param


@pytest.fixture(autouse=True)
def _torch_paths(request, monkeypatch):
    """For a test marked ``torch_paths``: ``CTRNN_TORCHRL_NATIVE=0`` and the kernels unloaded while it runs."""
    if request.node.get_closest_marker("torch_paths") is None:
        yield
        return
    monkeypatch.setenv("CTRNN_TORCHRL_NATIVE", "0")
    monkeypatch.setattr(_native, "_tried", False)  # library() reads the switch again (and says so once)
    monkeypatch.setattr(_native, "_lib", None)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "ctrnn_torchrl: CTRNN_TORCHRL_NATIVE=0")
        assert not _native.available()
        yield
