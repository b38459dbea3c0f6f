"""Cost of the CTRNN module against TorchRL's GRUModule of the same hidden size.

Both modules (hidden size 10; the CTRNN is the paper's 1-10-3-3 net with V, U
fed back) are measured in the same run, through their TensorDict interface:

(a) one step in step mode at batch 1 (the collection path, under no_grad):
    microseconds per call;
(b) forward + backward in recurrent mode over 64 trials of 120 steps (the BPTT
    training path; ``is_init`` at the first step of each trial): ms per call.

Then the agents' memories at the POMDP suite's budget (the registry's cores at a
GRU's parameters at 64 units, on 4 inputs): forward + backward in recurrent mode
over chunks of the lengths PPO trains on, ``[chunks, steps]``, against the GRU.

The rounds alternate between the two modules and the best round is kept, so
that load from other processes affects both alike.

    python benchmarks/ctrnn_module.py [--rounds 7] [--threads 1]
"""
from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict
from torchrl.modules import GRUModule, set_recurrent_mode

from ctrnn_torchrl.modules import CTRNNModule

HIDDEN = 10
BATCH, STEPS = 64, 120


def _modules():
    gru = GRUModule(1, HIDDEN, in_key="observation", out_key="gru_output")
    ctrnn = CTRNNModule(1, HIDDEN, context_size=3, output_size=3, feedback=(1, 2))
    return {"ctrnn": (ctrnn, "ctrnn_output"), "gru": (gru, "gru_output")}


def _step_inputs() -> TensorDict:
    """One step of a batch-1 rollout, mid-trial, with both modules' recurrent states."""
    return TensorDict(
        {
            "observation": torch.rand(1, 1),
            "is_init": torch.zeros(1, 1, dtype=torch.bool),
            "recurrent_state_ctrnn": torch.zeros(1, 6),
            "recurrent_state": torch.zeros(1, 1, HIDDEN),
        },
        [1],
    )


def _trial_inputs() -> TensorDict:
    is_init = torch.zeros(BATCH, STEPS, 1, dtype=torch.bool)
    is_init[:, 0] = True
    return TensorDict({"observation": torch.rand(BATCH, STEPS, 1), "is_init": is_init}, [BATCH, STEPS])


def _step(module, key, td):
    def run():
        with torch.no_grad():
            return module(td.copy())[key]

    return run


def _train(module, key, td):
    def run():
        with set_recurrent_mode(True):
            out = module(td.copy())[key]
        out.sum().backward()

    return run


def _train_fused(cell, td):
    """The loss's training path: the cell's scan with the hand-written BPTT."""
    x, u0 = td["observation"], torch.zeros(BATCH, cell.state_size)

    def run():
        out, ctx, _ = cell.scan(x, u0, fused=True)
        (out.sum() + ctx.sum()).backward()

    return run


def _floor(cell, td):
    """The bare native scan kernels, forward and BPTT, on buffers allocated beforehand (no autograd, no dispatch)."""
    from ctrnn_torchrl import _native
    from ctrnn_torchrl.envs.native import cell_weights

    lib = _native.library()
    x = td["observation"].reshape(1, BATCH, STEPS, 1).contiguous()
    S, H, R = cell.state_size, cell.hidden_size, len(cell._rec_idx)
    params = cell_weights(cell)  # one network: [1, ...]
    shape = _native.Shape(1, BATCH, STEPS, 1, H, S, R, _native.ptr(cell._rec_idx))
    u0 = torch.zeros(1, BATCH, S)
    new = torch.empty
    states, act = new(1, BATCH, STEPS, S), new(1, BATCH, STEPS, S)
    saved = [new(1, BATCH, STEPS, R), new(1, BATCH, STEPS, H), new(1, BATCH, STEPS, S), new(1, BATCH, STEPS, S)]
    g_act = torch.ones(1, BATCH, STEPS, S)
    grads = [new(1, BATCH, S)] + [torch.empty_like(p) for p in params]
    weights = _native.net(params)
    forward = _native.Scan(*map(_native.ptr, (x, u0, None, None, states, act, *saved)))
    backward = _native.Scan(*map(_native.ptr, (x, None, None, None, None, act, *saved, None, g_act, None, grads[0])),
                            grad=_native.net(grads[1:]))
    # the structs hold addresses, not the tensors: the closure keeps every one of them alive (it kept only the
    # parameters and gradients once, and the kernels wrote into freed buffers: a corrupted heap)
    keep = (params, grads, x, u0, states, act, saved, g_act)

    def run():
        assert keep
        lib.scan_forward_f32(shape, weights, forward)
        lib.scan_backward_f32(shape, weights, backward)

    return run


#: [chunks, steps] of the budget rows: CartPole's chunks of 32, Pendulum's of 128, and episodes of a few steps.
BUDGET_SHAPES = ((8, 32), (2, 128), (32, 8))


def _budget(kind: str, chunks: int, steps: int):
    """Forward + backward of the registry's ``kind`` core at the suite's budget over ``[chunks, steps]``."""
    from ctrnn_torchrl.modules.cores import core_parameters, make_core, units_for_budget

    size = 4
    target = core_parameters([make_core("gru", size, 64, prefix="b")])
    core = make_core(kind, size, units_for_budget(kind, size, target), prefix="a")
    primers = core.make_tensordict_primer().primers
    td = TensorDict({"observation": torch.randn(chunks, steps, size),
                     "is_init": torch.zeros(chunks, steps, 1, dtype=torch.bool),
                     **{k: torch.zeros(chunks, steps, *primers[k].shape) for k in primers.keys()}}, [chunks, steps])
    td["is_init"][:, 0] = True
    return _train(core, core.out_keys[0], td)


def _best(runs: dict, calls: int, rounds: int) -> dict:
    """Best-of-``rounds`` seconds per call of each function, rounds interleaved."""
    for run in runs.values():
        for _ in range(max(1, calls // 10)):  # warm-up
            run()
    best = dict.fromkeys(runs, float("inf"))
    for _ in range(rounds):
        for name, run in runs.items():
            start = time.perf_counter()
            for _ in range(calls):
                run()
            best[name] = min(best[name], (time.perf_counter() - start) / calls)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    modules = _modules()
    step_td, trial_td = _step_inputs(), _trial_inputs()
    step = _best({name: _step(m, k, step_td) for name, (m, k) in modules.items()}, 500, args.rounds)
    train = _best({name: _train(m, k, trial_td) for name, (m, k) in modules.items()}, 5, args.rounds)
    fused = _best({"ctrnn": _train_fused(modules["ctrnn"][0].cell, trial_td), "gru": _train(*modules["gru"], trial_td)},
                  5, args.rounds)
    fused_module = CTRNNModule(cell=modules["ctrnn"][0].cell, fused=True)
    module = _best({"ctrnn": _train(fused_module, "ctrnn_output", trial_td), "gru": _train(*modules["gru"], trial_td)},
                   5, args.rounds)
    floor = _best({"ctrnn": _floor(modules["ctrnn"][0].cell, trial_td), "gru": _train(*modules["gru"], trial_td)},
                  5, args.rounds)
    print(f"CTRNNModule(1, {HIDDEN}, context_size=3, output_size=3) vs GRUModule(1, {HIDDEN}); torch {torch.__version__}, "
          f"{args.threads} thread(s), best of {args.rounds} interleaved rounds")
    print(f"{'':44} {'CTRNN':>10} {'GRU':>10} {'ratio':>7} {'target':>7}")
    for label, best, unit, scale, target in (
        ("(a) step mode, batch 1 [us/call]", step, "us", 1e6, 1.0),
        (f"(b) recurrent fwd+bwd, {BATCH} x {STEPS} [ms/call]", train, "ms", 1e3, 2.0),
        ("(c) as (b), the loss's fused BPTT [ms/call]", fused, "ms", 1e3, 2.0),
        ("(d) as (b), CTRNNModule(fused=True) [ms/call]", module, "ms", 1e3, 2.0),
        ("floor: the bare scan kernels [ms/call]", floor, "ms", 1e3, None),
    ):
        ratio = best["ctrnn"] / best["gru"]
        print(f"{label:44} {best['ctrnn'] * scale:>10.2f} {best['gru'] * scale:>10.1f} {ratio:>7.2f} "
              f"{'<= ' + str(target) if target else '':>7}")
    print(f"ratio = CTRNN / GRU; ours / floor: (c) {fused['ctrnn'] / floor['ctrnn']:.2f}, "
          f"(d) {module['ctrnn'] / floor['ctrnn']:.2f} (goal <= 1.5)")
    print("\nThe suite's memories (a GRU's parameters at 64 units, 4 inputs), recurrent fwd+bwd [ms/call]:")
    print(f"{'[chunks, steps]':16} {'CTRNN':>8} {'GRU':>8} {'LSTM':>8} {'CTRNN/GRU':>10} {'LSTM/GRU':>9}")
    for chunks, steps in BUDGET_SHAPES:
        best = _best({k: _budget(k, chunks, steps) for k in ("ctrnn", "gru", "lstm")}, 5, args.rounds)
        print(f"{str([chunks, steps]):16} {best['ctrnn'] * 1e3:>8.2f} {best['gru'] * 1e3:>8.2f} {best['lstm'] * 1e3:>8.2f} "
              f"{best['ctrnn'] / best['gru']:>10.2f} {best['lstm'] / best['gru']:>9.2f}")


if __name__ == "__main__":
    main()
