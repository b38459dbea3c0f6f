"""A trained CTRNN controller as a file: save one, load it back as a noise-free TorchRL policy."""
from __future__ import annotations

import os
from pathlib import Path

from tensordict.nn import TensorDictSequential

from .._io import save_atomically
from ..lifecycle.files import load_file, non_finite
from .cell import CTRNNCell
from .ctrnn import CTRNNModule
from .head import ActorCriticHead

__all__ = ["AGENT_FORMAT", "POLICY_FORMAT", "load_policy", "save_agent_policy", "save_policy", "shipped_policies"]

#: The ``"format"`` entry of a policy file of the swing-up learners (a CTRNN and its actor-critic head).
POLICY_FORMAT = "ctrnn_torchrl.policy/1"
#: The ``"format"`` entry of a policy file of an agent recipe (:func:`save_agent_policy`).
AGENT_FORMAT = "ctrnn_torchrl.agent/1"


def save_policy(policy: TensorDictSequential, path: str | os.PathLike, *, metadata: dict | None = None) -> None:
    """Writes a ``TensorDictSequential(CTRNNModule, ActorCriticHead)`` policy (as ``BatchedLearners.policy_of`` gives).

    The file holds the network's sizes and settings, its weights, the head's
    units and action range, and ``metadata`` (e.g. the learner's seed, the
    trial it was taken at, its noise-free return); :func:`load_policy` reads it
    back. Written atomically: a kill or a full disk during the write leaves the previous file
    (and :class:`~ctrnn_torchrl._io.WriteError` says so in one line).
    """
    module, head = policy[0], policy[1]
    if not isinstance(module, CTRNNModule) or not isinstance(head, ActorCriticHead):
        raise TypeError(
            f"save_policy expects TensorDictSequential(CTRNNModule, ActorCriticHead, ...), "
            f"got {type(module).__name__}, {type(head).__name__}."
        )
    _refuse_non_finite(module.cell.state_dict(), path, "write")
    cell = module.cell
    state = {
        "format": POLICY_FORMAT,
        "cell": {
            "input_size": cell.input_size, "hidden_size": cell.hidden_size, "context_size": cell.context_size,
            "output_size": cell.output_size, "tau": cell.tau.detach().clone().tolist(), "learn_tau": cell.learn_tau,
            "psi": float(cell.psi[0]), "dt": cell.dt, "feedback": list(cell.feedback),
        },
        "weights": {k: v.detach().clone() for k, v in cell.state_dict().items()},
        "module_keys": {"in_keys": list(module.in_keys), "out_keys": list(module.out_keys)},
        "head": {
            "indices": {str(k): list(v) for k, v in head.indices.items()}, "low": head.low, "high": head.high,
            "in_key": head.in_keys[0], "action_key": head.action_key, "value_key": head.value_key,
            "prediction_key": head.prediction_key,
        },
        "metadata": dict(metadata or {}),
    }
    save_atomically(state, Path(path), what="policy file")


def save_agent_policy(policy, spec: dict, path: str | os.PathLike, *, metadata: dict | None = None) -> None:
    """Writes an agent's noise-free policy (:func:`~ctrnn_torchrl.modules.agents.policy_from_spec` of ``spec``) and its weights.

    ``policy`` is the module (or its ``state_dict``); ``spec`` what rebuilds it
    (the memory kind, sizes, action, the core's settings, a frozen observation
    normalisation); ``metadata`` what a reader needs besides (the task, the
    seed, ``"config"`` for the swing-up env, ``"memory_key"``: the features
    the GIF's memory trace reads). :func:`load_policy` reads it back. Written
    atomically; a policy whose weights are not finite is refused (``ValueError``).
    """
    weights = policy if isinstance(policy, dict) else policy.state_dict()
    _refuse_non_finite(weights, path, "write")
    state = {"format": AGENT_FORMAT, "spec": dict(spec),
             "weights": {k: v.detach().clone() for k, v in weights.items()},
             "metadata": dict(metadata or {})}
    save_atomically(state, Path(path), what="policy file")


def _refuse_non_finite(weights: dict, path, verb: str) -> None:
    """``ValueError`` naming the weights that hold a NaN or an infinity: no policy file holds a diverged network."""
    bad = non_finite(weights)
    if bad:
        raise ValueError(f"{path}: refusing to {verb} a policy whose weights are not finite ({', '.join(bad[:4])}"
                         f"{', ...' if len(bad) > 4 else ''}): the network diverged.")


def shipped_policies() -> dict[str, Path]:
    """The trained controllers installed with the package, by name: ``{"swingup-seed13": <path>, ...}``.

    Examples:
        >>> sorted(shipped_policies())
        ['swingup-seed13']
    """
    from importlib.resources import files

    folder = files("ctrnn_torchrl") / "policies"
    return {Path(str(f)).stem: Path(str(f)) for f in folder.iterdir() if str(f).endswith(".pt")}


def load_policy(path: str | os.PathLike) -> TensorDictSequential:
    """A saved controller as a TorchRL policy: a swing-up learner's ``TensorDictSequential(CTRNNModule, ActorCriticHead)``,
    or an agent recipe's actor (:func:`save_agent_policy`: a ``ProbabilisticActor``; run it under
    ``set_exploration_type(ExplorationType.DETERMINISTIC)`` for its noise-free action).
    ``path`` is a file, or the name of a controller installed with the package
    (:func:`shipped_policies`, e.g. ``"swingup-seed13"``).

    A learner's policy reads ``"observation"`` and the recurrent state and writes
    ``"action"`` (and ``"state_value"``, the context, ...). An env it runs in
    needs the module's primer, as for any recurrent TorchRL module, and the
    observation the policy learnt on: a run's files hold the learner's config
    in ``metadata["config"]``, and ``make_swingup_env(**swingup_env_kwargs(
    policy.metadata["config"]))`` builds that env (``ctrnn_torchrl.envs``).

    Examples:
        >>> import tempfile, os
        >>> from ctrnn_torchrl.envs import make_swingup_env
        >>> from ctrnn_torchrl.learners import BatchedLearners, LearnerConfig
        >>> learners = BatchedLearners([0], LearnerConfig(epochs=1))
        >>> path = os.path.join(tempfile.mkdtemp(), "policy.pt")
        >>> save_policy(learners.policy_of(0), path, metadata={"seed": 0})
        >>> policy = load_policy(path)
        >>> env = make_swingup_env(max_steps=400)
        >>> env = env.append_transform(policy[0].make_tensordict_primer())
        >>> env.rollout(400, policy)["next", "reward"].shape
        torch.Size([400, 1])
        >>> policy.metadata["seed"]
        0
        >>> load_policy("swingup-seed13").metadata["seed"]  # a controller shipped with the package, by name
        13

    Raises:
        ValueError: naming the file, if it is not a policy file of this package, if its weights are not
            finite (a diverged network), or if loading it would run code (it is read with
            ``weights_only=True``: :class:`~ctrnn_torchrl.lifecycle.UnsafeFile`, nothing of it runs).
    """
    shipped = shipped_policies()
    if isinstance(path, str) and path in shipped and not Path(path).exists():
        path = shipped[path]
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such policy file, nor a shipped policy (shipped: {', '.join(sorted(shipped))}).")
    state = load_file(path, what="policy file")  # weights_only: nothing in the file runs (UnsafeFile, a ValueError)
    if isinstance(state, dict) and state.get("format") == AGENT_FORMAT:
        from .agents import policy_from_spec

        if not isinstance(state.get("spec"), dict) or not isinstance(state.get("weights"), dict):
            raise ValueError(f"{path}: an agent policy file without its spec or weights.")
        _refuse_non_finite(state["weights"], path, "load")
        try:
            policy = policy_from_spec(state["spec"])
            policy.load_state_dict(state["weights"])
        except (KeyError, TypeError, ValueError, RuntimeError) as err:
            detail = str(err).strip().splitlines()[0] if str(err).strip() else ""
            raise ValueError(f"{path}: an agent policy file that does not build ({type(err).__name__}: "
                             f"{detail[:160]}).") from None
        policy.metadata = state.get("metadata", {})
        return policy
    if not isinstance(state, dict) or state.get("format") != POLICY_FORMAT:
        raise ValueError(f"{path}: not a ctrnn_torchrl policy file (no format {POLICY_FORMAT!r} or {AGENT_FORMAT!r}).")
    missing = [k for k in ("cell", "weights", "module_keys", "head") if not isinstance(state.get(k), dict)]
    if missing:
        raise ValueError(f"{path}: a policy file without {', '.join(missing)}.")
    _refuse_non_finite(state["weights"], path, "load")
    try:
        return _learner_policy(state)
    except (KeyError, TypeError, ValueError, RuntimeError, IndexError, StopIteration) as err:
        detail = str(err).strip().splitlines()[0] if str(err).strip() else ""
        raise ValueError(f"{path}: a policy file that does not build ({type(err).__name__}: {detail[:160]}).") from None


def _learner_policy(state: dict) -> TensorDictSequential:
    """The ``TensorDictSequential(CTRNNModule, ActorCriticHead)`` a learner's policy file holds."""
    c = state["cell"]
    cell = CTRNNCell(
        c["input_size"], c["hidden_size"], c["context_size"], c["output_size"], tau=c["tau"],
        learn_tau=c["learn_tau"], psi=c["psi"], dt=c["dt"], feedback=tuple(c["feedback"]),
    )
    cell.load_state_dict(state["weights"])
    module = CTRNNModule(cell=cell, in_keys=state["module_keys"]["in_keys"], out_keys=state["module_keys"]["out_keys"])
    h = state["head"]
    indices = {k: tuple(v) for k, v in h["indices"].items()}
    action_key = h["action_key"]
    value_key = h.get("value_key") or next(  # files written before the head's keys were saved: by name
        k for k in indices if k not in (action_key,) and indices[k][1] == 1 and "value" in k)
    prediction = [k for k in indices if k not in (action_key, value_key)]
    head = ActorCriticHead(
        indices[prediction[0]][0] if prediction else None, indices[value_key][0], indices[action_key][0],
        prediction_size=indices[prediction[0]][1] if prediction else 1, low=h["low"], high=h["high"],
        in_key=h["in_key"], value_key=value_key, action_key=action_key,
        **({"prediction_key": prediction[0]} if prediction else {}),
    )
    policy = TensorDictSequential(module, head)
    policy.metadata = state.get("metadata", {})
    return policy
