"""A core of one's own, in one file and one registration: a leaky average of tanh features (``--core toy``).

It follows TorchRL's recurrent-module contract as GRUModule does: it reads its input, its state and
``"is_init"``, writes its features and ``("next", state)``, starts from zero at ``is_init``, runs one step
per call outside recurrent mode and whole sequences (time on the second-last dim) inside it, and makes the
primer that carries its state in an env.
"""
from __future__ import annotations

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.modules import recurrent_mode

from ctrnn_torchrl.modules.cores import register_core


class LeakyAverage(TensorDictModuleBase):
    def __init__(self, input_size, hidden_size, *, prefix, in_key, out_key, leak=0.5):
        super().__init__()
        self.proj = torch.nn.Linear(input_size, hidden_size)
        self.leak, self.hidden_size = float(leak), hidden_size
        self.in_keys = [in_key, f"{prefix}_state", "is_init"]
        self.out_keys = [out_key, ("next", f"{prefix}_state")]

    def make_tensordict_primer(self):
        return TensorDictPrimer({self.in_keys[1]: Unbounded(shape=(self.hidden_size,))}, expand_specs=True)

    def forward(self, tensordict):
        x = torch.tanh(self.proj(tensordict.get(self.in_keys[0])))
        state, init = tensordict.get(self.in_keys[1]), tensordict.get("is_init")
        if recurrent_mode():  # [..., T, F]: from the state stored at the first step
            h, out = state[..., 0, :], []
            for t in range(x.shape[-2]):
                h = torch.where(init[..., t, :], torch.zeros_like(h), h)
                h = self.leak * h + (1 - self.leak) * x[..., t, :]
                out.append(h)
            out = torch.stack(out, -2)
        else:
            h = torch.where(init, torch.zeros_like(state), state)
            out = self.leak * h + (1 - self.leak) * x
        tensordict.set(self.out_keys[0], out)
        tensordict.set(self.out_keys[1], out)
        return tensordict


def register() -> None:
    register_core("toy", LeakyAverage, settings={"leak": 0.5}, replace=True)
