"""The closed-form continuous-time cell (CfC, Hasani et al. 2022) of the ``ncps`` package as a core: ``--core cfc``.

The CTRNN's closest published relative, a liquid time-constant network solved
in closed form, registered in the core registry by this one file (the optional
extra ``ncps``: ``pip install "ctrnn-torchrl[suite]"``). :class:`CfCModule`
wraps ``ncps.torch.CfCCell`` in TorchRL's recurrent-module contract, as
``GRUModule`` does: it reads its input, ``f"{prefix}_state"`` and ``"is_init"``,
writes its features and ``("next", state)``, starts from zero at ``is_init``,
runs one step per call outside recurrent mode and whole sequences (time on the
second-last dim) inside it.
"""
from __future__ import annotations

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.modules import recurrent_mode

__all__ = ["CfCModule"]


class CfCModule(TensorDictModuleBase):
    """A CfC cell of ``hidden_size`` units over ``in_key``, with its state under ``f"{prefix}_state"``.

    Keyword Args:
        backbone_units, backbone_layers: the cell's backbone MLP (``ncps``' defaults 128 and 1; the
            registry's default 32 keeps the core near a GRU's parameters at the same units).
        mode: ``ncps``' ``"default"``, ``"pure"`` or ``"no_gate"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> core = CfCModule(3, 8, prefix="actor", in_key="observation", out_key="actor_embed")
        >>> td = TensorDict({"observation": torch.rand(4, 3), "actor_state": torch.zeros(4, 8),
        ...                  "is_init": torch.ones(4, 1, dtype=torch.bool)}, [4])
        >>> core(td)["actor_embed"].shape, core.make_tensordict_primer().primers["actor_state"].shape
        (torch.Size([4, 8]), torch.Size([8]))
    """

    def __init__(self, input_size: int, hidden_size: int, *, prefix: str, in_key, out_key, backbone_units: int = 32,
                 backbone_layers: int = 1, mode: str = "default") -> None:
        from ncps.torch import CfCCell

        super().__init__()
        self.cell = CfCCell(input_size, hidden_size, mode=mode, backbone_units=backbone_units,
                            backbone_layers=backbone_layers)
        self.hidden_size = hidden_size
        self.in_keys = [in_key, f"{prefix}_state", "is_init"]
        self.out_keys = [out_key, ("next", f"{prefix}_state")]

    def make_tensordict_primer(self) -> TensorDictPrimer:
        return TensorDictPrimer({self.in_keys[1]: Unbounded(shape=(self.hidden_size,))}, expand_specs=True)

    def _step(self, x: torch.Tensor, h: torch.Tensor, init: torch.Tensor) -> torch.Tensor:
        h = torch.where(init, torch.zeros_like(h), h)
        shape = x.shape[:-1]
        out, _ = self.cell(x.reshape(-1, x.shape[-1]), h.reshape(-1, h.shape[-1]), 1.0)
        return out.reshape(*shape, self.hidden_size)

    def forward(self, tensordict):
        x, state, init = (tensordict.get(k) for k in self.in_keys)
        if recurrent_mode():  # [..., T, F], from the state stored at the first step
            h, outs = state[..., 0, :], []
            for t in range(x.shape[-2]):
                h = self._step(x[..., t, :], h, init[..., t, :])
                outs.append(h)
            out = torch.stack(outs, -2)
        else:
            out = self._step(x, state, init)
        tensordict.set(self.out_keys[0], out)
        tensordict.set(self.out_keys[1], out)
        return tensordict


def _check(settings: dict, hidden: int) -> dict:
    out = dict(settings)
    for name in ("backbone_units", "backbone_layers"):
        if not isinstance(out[name], int) or isinstance(out[name], bool) or out[name] < 1:
            raise ValueError(f"{name}: expected an int >= 1, got {out[name]!r}")
    if out["mode"] not in ("default", "pure", "no_gate"):
        raise ValueError(f"mode: expected 'default', 'pure' or 'no_gate', got {out['mode']!r}")
    return out


def register() -> bool:
    """Registers ``"cfc"`` if ``ncps`` is installed; whether it is."""
    import importlib.util

    from .cores import register_core

    if importlib.util.find_spec("ncps") is None:
        return False
    register_core("cfc", CfCModule, settings={"backbone_units": 32, "backbone_layers": 1, "mode": "default"},
                  check=_check, label="CfC", replace=True)
    return True
