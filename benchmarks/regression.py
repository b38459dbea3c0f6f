"""A bit-for-bit record of what the learners compute, to hold a refactoring to "no change of behaviour".

    python benchmarks/regression.py record before.pt           # on the old commit (PYTHONPATH=<its tree>)
    python benchmarks/regression.py record after.pt            # on the new one
    python benchmarks/regression.py compare before.pt after.pt # torch.equal on every tensor, == on the rest

``record`` runs, for each setting below, ``BatchedLearners([0, 1, 2], config,
evaluate_every_update=True)`` for 12 updates and keeps every update's returns,
stored/hold flags, collected trials (every key), losses, noise-free evaluation
and balance flags, the noise std and the learning rate of the schedules, then the
final weights, Adam state, databases, noise streams and a 20 s noise-free trial
of each network; plus the shipped policy's 20 s rollout
(``load_policy("swingup-seed13")``, native and ``env.rollout``) and the bare
kernels on fixed random inputs (the scan and its BPTT in float32 and float64,
one update's training in float64, float32 one by one and 16 in SIMD lanes).
With ``CTRNN_TORCHRL_NATIVE=0`` it records the torch paths instead (two settings,
fewer epochs). ``compare`` names every difference and exits 1 if there is one.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import re
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
UPDATES = 12
SEEDS = [0, 1, 2]


def settings(native: bool) -> dict:
    from ctrnn_torchrl.learners import PRESETS

    default, paper = PRESETS["default"], PRESETS["paper"]
    if not native:  # the torch paths: env.rollout, the loss module and torch.optim.Adam
        return {"default": (default.replace(epochs=20), None), "paper": (paper, None)}
    per_learner = [{"phi": 20.0, "tau": [5.0, 1.0, 1.0, 5.0, 5.0, 5.0]},
                   {"phi": 80.0, "sigma_start": 0.3, "train_trials": 2, "tau_value": 5.0},
                   {"sigma_decay_trials": 7, "sigma_end": 0.01}]
    return {
        "default": (default, None),
        "paper": (paper, None),
        "learn_tau": (default.replace(learn_tau=True, tau_feedback=None, epochs=50), None),
        "full_observation_no_context": (default.replace(full_observation=True, context_size=0), None),
        "euler_linear_stored_targets": (paper.replace(integrator="euler", angle_mapping="linear",
                                                      recompute_targets=False, trials_per_update=3,
                                                      threshold_window=20, lr_end=0.002, lr_decay_trials=30),
                                        per_learner),
    }


def flat(value, prefix="") -> dict:
    """Nested dicts, lists, tuples and tensordicts as ``{path: leaf}``."""
    from tensordict import TensorDictBase

    out = {}
    if isinstance(value, TensorDictBase):
        value = {".".join(k) if isinstance(k, tuple) else k: v for k, v in value.items(True, True)}
    if isinstance(value, dict):
        for k, v in value.items():
            out.update(flat(v, f"{prefix}/{k}"))
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            out.update(flat(v, f"{prefix}[{i}]"))
    elif torch.is_tensor(value):
        out[prefix] = value.detach().clone()
    else:
        out[prefix] = value
    return out


def record_setting(name, config, overrides) -> dict:
    from ctrnn_torchrl.learners import BatchedLearners

    t0 = time.perf_counter()
    learners = BatchedLearners(SEEDS, config, overrides, evaluate_every_update=True)
    rec = {"native": learners.native, "native_train": learners.native_train}
    for u in range(UPDATES):
        rec[f"update{u}/sigma"] = learners.sigma(learners.trial).clone()
        result = learners.run_trial()
        for key, value in result.items():
            if not key.endswith("_s"):  # timings
                rec.update(flat(value, f"update{u}/{key}"))
        rec[f"update{u}/noise"] = learners.noise.noise.clone()
        rec[f"update{u}/lr"] = learners.optimizer.param_groups[0]["lr"]
    rec.update(flat(learners.state_dict(), "final/state"))
    rec.update(flat(learners.evaluate(400), "final/evaluate400"))
    print(f"  {name}: native={learners.native} native_train={learners.native_train} "
          f"{time.perf_counter() - t0:.1f} s", flush=True)
    return {f"{name}/{k}": v for k, v in rec.items()}


def record_policy() -> dict:
    from ctrnn_torchrl import load_policy
    from ctrnn_torchrl.envs import make_swingup_env, swingup_env_kwargs
    from ctrnn_torchrl.envs.native import policy_rollout

    policy = load_policy("swingup-seed13")
    env = make_swingup_env(max_steps=400, **swingup_env_kwargs(policy.metadata["config"]))
    env.append_transform(policy[0].make_tensordict_primer())
    out = {}
    for name, rollout in (("native", policy_rollout(env, policy, 400)), ("env_rollout", env.rollout(400, policy))):
        out.update(flat(rollout, f"policy/{name}"))
        print(f"  policy {name}: return {float(rollout['next', 'reward'].sum()):.4f}", flush=True)
    return out


def record_kernels() -> dict:
    """The kernels on fixed random inputs: the scan's values and gradients, one update's training."""
    import copy

    from tensordict import TensorDict

    from ctrnn_torchrl import _native
    from ctrnn_torchrl.modules import CTRNNCell
    from ctrnn_torchrl.objectives import CTRNNActorCriticLoss
    from ctrnn_torchrl.objectives.native_train import native_train_epochs

    out = {}
    for dtype in (torch.float32, torch.float64):
        g = torch.Generator().manual_seed(5)
        torch.manual_seed(1)
        cells = [CTRNNCell(2, 6, 3, 4, feedback=(1, 2), tau=[5, 1.5, 1.2, 3, 2, 4, 6], learn_tau=True).to(dtype)
                 for _ in range(3)]
        params = TensorDict.from_modules(*cells, as_module=True)
        x = torch.rand(3, 4, 9, 2, dtype=dtype, generator=g, requires_grad=True)
        u0 = torch.rand(3, 4, 7, dtype=dtype, generator=g, requires_grad=True)
        is_init = torch.zeros(3, 4, 9, 1, dtype=torch.bool)
        is_init[0, 1, 4] = is_init[2, 3, 0] = True
        leaves = [x, u0] + [v for v in params.values(True, True) if v.requires_grad]
        with params.to_module(cells[0]):
            o, c, last = cells[0].scan(x, u0, is_init, fused=True)
            w = torch.rand(o.shape, dtype=dtype, generator=g)
            grads = torch.autograd.grad((o * w).sum() + c.pow(2).sum() + last.sum(), leaves)
        out.update(flat([o, c, last, *grads], f"kernels/scan_{dtype}"))
        if not _native.available():
            continue
        n, m, t = 18, 4, 30
        cells = [CTRNNCell(1, 5, 2, 3, feedback=(1, 2), tau=[5, 1, 1, 3, 3]).to(dtype) for _ in range(n)]
        params = TensorDict.from_modules(*cells, as_module=True)
        mask = torch.ones(n, m, t, dtype=torch.bool)
        mask[0, 1, 20:] = False
        mask[1, 3] = False
        mask[17, 2, 5:] = False

        def r(*shape):
            return torch.rand(*shape, dtype=dtype, generator=g)

        batch = TensorDict({"observation": r(n, m, t, 1), ("next", "observation"): r(n, m, t, 1),
                            "action": r(n, m, t, 1) * 4 - 2, ("next", "reward"): r(n, m, t, 1),
                            "state_value": r(n, m, t, 1), "mask": mask}, [n, m, t])
        for recompute in (True, False):
            loss = CTRNNActorCriticLoss(cells[0], phi=torch.rand(n, generator=g) * 80 + 10,
                                        tau_value=torch.rand(n, generator=g) * 10 + 2, recompute_targets=recompute,
                                        action_coeff=3.0, ensemble_params=params)
            for lanes in ((True, False) if dtype == torch.float32 else (False,)):
                p = copy.deepcopy(params)
                weights = [p.get(k) for k in ("w_in", "w_rec", "b_hidden", "w_out", "b_out")]
                optimizer = torch.optim.Adam(weights, lr=0.01)
                with p.to_module(cells[0]):
                    rate = cells[0].dt / cells[0].tau
                    coef = [(1.0 - rate).detach(), (rate * cells[0].psi).detach(), (-0.5 * rate * cells[0].psi).detach()]
                losses = native_train_epochs(loss, weights, coef, batch, optimizer, 7, lanes=lanes)
                key = f"kernels/train_{dtype}_recompute{recompute}_lanes{lanes}"
                out.update(flat([weights, [optimizer.state[w_] for w_ in weights], losses], key))
    return out


def record(path: str) -> None:
    torch.set_num_threads(1)
    from ctrnn_torchrl import _native

    native = _native.available()
    print(f"recording ({'native kernels' if native else 'torch paths'}) from {_native.__file__}", flush=True)
    out = {"_native": native}
    for name, (config, overrides) in settings(native).items():
        out.update(record_setting(name, config, overrides))
    out.update(record_policy())
    out.update(record_kernels())
    torch.save(out, path)
    print(f"{len(out)} entries -> {path}")


def _same(a, b) -> bool:
    if torch.is_tensor(a) or torch.is_tensor(b):
        return torch.is_tensor(a) and torch.is_tensor(b) and a.dtype == b.dtype and a.shape == b.shape \
            and torch.equal(a, b)
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b


def compare(before: str, after: str, allow=()) -> int:
    """Every entry of ``before`` against ``after``; ``allow``: regular expressions of entries that may be absent
    from ``after`` or differ (e.g. the config entries of a deleted field), each reported by count."""
    from ctrnn_torchrl.lifecycle import UnsafeFile, load_file

    try:  # weights_only: a record is tensors and plain values; one that would run code is refused
        a, b = load_file(before, what="record"), load_file(after, what="record")
    except (UnsafeFile, ValueError) as err:
        print(f"regression.py: error: {err}", file=sys.stderr)
        return 2
    patterns = [re.compile(p) for p in allow]
    allowed = {k for k in a if any(p.search(k) for p in patterns)}
    only_a = sorted(set(a) - set(b) - allowed)
    only_b = sorted(set(b) - set(a))
    same = {k for k in set(a) & set(b) if _same(a[k], b[k])}
    differ = sorted(set(a) & set(b) - same - allowed)
    tensors = sum(torch.is_tensor(a[k]) for k in same)
    print(f"{len(same)} entries equal ({tensors} tensors by torch.equal) of {len(a)} before, {len(b)} after")
    for p in patterns:
        hits = [k for k in allowed if p.search(k) and not (k in same)]
        print(f"  allowed to differ or go, {p.pattern!r}: {len(hits)} entries")
    for title, keys in (("only in before", only_a), ("only in after", only_b), ("different", differ)):
        if keys:
            print(f"{title} ({len(keys)}):")
            for k in keys[:40]:
                print(f"  {k}" + (f": {a[k]!r} vs {b[k]!r}" if title == "different" and not torch.is_tensor(a[k]) else ""))
    if not (only_a or only_b or differ):
        print("all equal")
    return int(bool(only_a or only_b or differ))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="cmd", required=True)
    sub.add_parser("record").add_argument("path")
    cmp = sub.add_parser("compare")
    cmp.add_argument("before")
    cmp.add_argument("after")
    cmp.add_argument("--allow", nargs="*", default=[],
                     help="regular expressions of entries that may be absent after or differ (each one reported)")
    args = parser.parse_args()
    if args.cmd == "record":
        record(args.path)
    else:
        sys.exit(compare(args.before, args.after, args.allow))


if __name__ == "__main__":
    main()
