"""What every agent of the package is made of: a task, a config with per-task defaults, and one interface to the harness.

An agent (PPO, SAC, yours) is a class with a config dataclass (subclassing
:class:`AgentConfig`) and the methods :class:`Agent` lists: it builds its env,
networks, losses, optimisers and TorchRL ``Collector`` for one core and one
seed, and trains on a collected batch. Everything around that is the harness's
(:class:`~ctrnn_torchrl.agents.AgentRun`): evaluation, the swing-up's balance
checks, logs, checkpoints, resumes, signals, the outputs; and its command line
(:func:`~ctrnn_torchrl.agents.main`).
"""
from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar, Iterable

import torch

from .._constants import TRIAL_STEPS
from ..analysis.evaluation import evaluate_policy, robust_balance
from ..envs.memory import CUE_TASKS
from ..envs.pomdp import SWINGUP, episode_steps, make_task_env

__all__ = ["Agent", "AgentConfig", "Task", "collector_devices", "config_fields", "setting"]


def collector_devices(device: torch.device) -> dict:
    """A ``Collector``'s device keywords, the TorchRL way: the envs on the CPU, the policy and the batches on
    ``device`` (none on the CPU, where everything is)."""
    return {} if device.type == "cpu" else {"policy_device": device, "storing_device": device, "env_device": "cpu"}


def setting(default: Any = None, help: str = "", **checks) -> Any:
    """A config field with its ``--flag``'s help and its checks (``low``, ``high``, ``strict``, ``choices``).

    ``low``/``high`` bound a number (``strict=True``: ``> low``); ``choices`` list the values a text may take.
    """
    return field(default=default, metadata={"help": help, **checks})


@dataclass(frozen=True)
class Task:
    """What an agent trains on: ``"swingup"`` (the paper's task) or a Gymnasium id, and how it is observed.

    Attributes:
        name: :data:`~ctrnn_torchrl.envs.SWINGUP` or a Gymnasium id (``module:EnvId`` for one of yours).
        hide: the observation entries removed (a Gymnasium task's).
        full_observation: the swing-up with the speed observed; a Gymnasium task with nothing hidden.
        radians: the swing-up's observation in rad (and rad/s), centred, not the paper's ``[0, 1]``.
        last_action: the previous action appended to the observation (zero at a reset).
        noise: the std of Gaussian noise on what is seen (0: none).
        action: a cue task's action, ``"discrete"`` or ``"box"`` (what the agent drives).
    """

    name: str
    hide: tuple[int, ...] = ()
    full_observation: bool = False
    radians: bool = False
    last_action: bool = False
    noise: float = 0.0
    action: str = "discrete"

    @property
    def swingup(self) -> bool:
        return self.name == SWINGUP

    @property
    def episode_steps(self) -> int:
        return episode_steps(self.name)

    def env_kwargs(self) -> dict:
        """The keywords of :func:`~ctrnn_torchrl.envs.make_task_env` (and of evaluation) beside ``hide``."""
        out = {"full_observation": self.full_observation, "radians": self.radians} if self.swingup else {}
        out["last_action"] = self.last_action
        if self.noise:
            out["noise"] = self.noise
        if self.name in CUE_TASKS:
            out.update(full_observation=self.full_observation, action=self.action)
        return out

    def make_env(self, num_envs: int, seed: int):
        """``num_envs`` copies of the task, env ``k`` seeded ``seed + k``."""
        return make_task_env(self.name, num_envs, hide=list(self.hide), seed=seed, **self.env_kwargs())

    def evaluate(self, policy, *, primers=(), transforms=(), episodes: int) -> dict:
        """The evaluation protocol (:func:`~ctrnn_torchrl.analysis.evaluation.evaluate_policy`) on this task."""
        return evaluate_policy(self.name, policy, hide=list(self.hide), primers=primers, transforms=transforms,
                               episodes=episodes, **self.env_kwargs())

    def robust(self, policy, *, primers=(), transforms=()) -> bool:
        """The swing-up's 20 s test (:func:`~ctrnn_torchrl.analysis.evaluation.robust_balance`)."""
        return robust_balance(policy, primers=primers, transforms=transforms, **self.env_kwargs())

    def random_returns(self, episodes: int) -> list[float]:
        """The evaluation protocol's returns of uniformly random actions: a score's zero (the suite's).

        The same in every process: the actions are drawn with torch's generator seeded from ``EVAL_SEED``
        (and the caller's generator left as it was).
        """
        from ..analysis.evaluation import EVAL_SEED, evaluate_policy

        env = self.make_env(1, 0)
        spec = env.action_spec_unbatched
        env.close()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(EVAL_SEED)
            return evaluate_policy(self.name, lambda td: td.set("action", spec.rand(td.batch_size)),
                                   hide=list(self.hide), episodes=episodes, **self.env_kwargs())["returns"]

    def trial(self, frames: int) -> int:
        """The swing-up's trials in ``frames`` steps."""
        return frames // TRIAL_STEPS


@dataclass(frozen=True)
class AgentConfig:
    """The settings every agent has; an agent's own config subclasses it (one ``--flag`` per field).

    A field left ``None`` here takes its task's value (the agent's ``TASK_DEFAULTS``).
    """

    frames: int = setting(100_000, "environment steps per run", low=1)
    hidden: int = setting(64, "units of every core (a task may give a core its own)", low=1)
    head: int = setting(64, "units of the heads' hidden layers", low=1)
    evals: int = setting(10, "evaluation points over the budget", low=1)
    eval_episodes: int = setting(20, "noise-free episodes per evaluation", low=1)
    keep: bool = setting(False, "the swing-up's: after each balanced check the 20 s test, and policy.pt the last "
                                "policy that passed it if the final one fails it")

    def check(self) -> None:
        """``ValueError`` naming the first field whose value its :func:`setting` checks refuse."""
        for f in dataclasses.fields(self):
            value, meta = getattr(self, f.name), f.metadata
            if value is None:
                continue
            if "choices" in meta and value not in meta["choices"]:
                raise ValueError(f"{f.name}: expected one of {', '.join(map(str, meta['choices']))}, got {value!r}")
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                if not math.isfinite(value):
                    raise ValueError(f"{f.name}: expected a finite number, got {value!r}")
                low, high = meta.get("low"), meta.get("high")
                if low is not None and (value <= low if meta.get("strict") else value < low):
                    raise ValueError(f"{f.name}: expected a number {'>' if meta.get('strict') else '>='} {low}, "
                                     f"got {value!r}")
                if high is not None and value > high:
                    raise ValueError(f"{f.name}: expected a number <= {high}, got {value!r}")


def config_fields(cls: type) -> list[tuple[dataclasses.Field, type]]:
    """Each field of a config dataclass with its type (``Optional[X]`` as ``X``), in order."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        args = [a for a in typing.get_args(kind) if a is not type(None)]
        union = typing.get_origin(kind) in (typing.Union, types.UnionType)
        out.append((f, args[0] if union and len(args) == 1 else kind))
    return out


class Agent:
    """The interface an agent gives the harness (:class:`~ctrnn_torchrl.agents.AgentRun`); subclass it.

    The constructor ``Agent(config, task, core, settings, units, seed, device)`` builds
    everything (the harness has seeded torch with ``seed`` before) and sets:

    Attributes:
        collector: the TorchRL ``Collector`` of the training batches.
        frames_per_batch: the frames of each of its batches.
        policy: the actor the evaluations run (noise-free, under ``ExplorationType.DETERMINISTIC``).
        learning_starts: frames before which no update runs (the swing-up's balance checks wait too).
        cores: the agent's memories (``metrics.json`` counts their parameters; the registry describes them).
    """

    #: The agent's name (``"ppo"``): the checkpoint's and the metrics' ``"agent"``.
    name: ClassVar[str] = ""
    #: The agent's config dataclass.
    config_class: ClassVar[type[AgentConfig]] = AgentConfig
    #: Per task, the config's values there (``None`` fields of ``config_class`` are filled from it).
    task_defaults: ClassVar[dict[str, dict]] = {}
    #: Per task, per core, the core's settings there (``"hidden"`` gives the core its own units; a
    #: callable of the units, e.g. a spread of time constants, is called with them).
    core_defaults: ClassVar[dict[str, dict[str, dict]]] = {}
    #: What the agent needs of a task's action (``"box"``: SAC's), else any box or discrete action.
    actions: ClassVar[str] = "any"
    #: The config field of the replay buffer's capacity in steps, if the agent has one (checked against memory).
    replay_field: ClassVar[str | None] = None

    collector: Any
    frames_per_batch: int
    policy: Any
    cores: list
    learning_starts: int = 0

    def __init__(self, config: AgentConfig, task: Task, core: str, settings: dict, units: int) -> None:
        """Keeps what every agent is built from (a subclass's constructor, which takes ``seed`` and ``device``
        too, calls this first)."""
        self.config, self.task, self.kind, self.settings, self.units = config, task, core, settings, units

    @classmethod
    def preflight(cls, config: AgentConfig, task: Task, units: dict[str, int]) -> None:
        """Checks, before any folder is made, what the command line cannot: that the task's action suits the
        agent (:attr:`actions`; ``ValueError``) and that its replay buffer fits in memory (``MemoryError``:
        a step as the env and the actor core's primer make it, times the config's :attr:`replay_field`)."""
        from torchrl.data import Bounded, Categorical, OneHot

        from ..lifecycle.limits import check_memory, human_bytes
        from ..modules.cores import get_core, make_core

        env = task.make_env(1, 0)
        spec = env.action_spec_unbatched
        kinds = (Bounded,) if cls.actions == "box" else (Bounded, OneHot, Categorical)
        if not isinstance(spec, kinds):
            needs = "a box action" if cls.actions == "box" else "a box or discrete action"
            raise ValueError(f"{cls.name.upper()} here needs {needs}, the task's is {type(spec).__name__} {tuple(spec.shape)}")
        capacity = getattr(config, cls.replay_field) if cls.replay_field else 0
        if capacity:
            core = next((c for c in units if get_core(c).recurrent), None)
            if core is not None:
                size = env.observation_spec_unbatched["observation"].shape[-1]
                env.append_transform(make_core(core, size, units[core], prefix="actor").make_tensordict_primer())
            per_step = env.fake_tensordict().bytes()
            flag = "--" + cls.replay_field.replace("_", "-")
            check_memory(per_step * capacity, f"{flag} {capacity} ({human_bytes(per_step)} a step)")
        env.close()

    def update(self, batch, frames: int) -> dict[str, float]:
        """Trains on one collected ``batch`` (``frames`` collected so far, this batch's included); returns the
        scalars to log (the losses, ...). An empty dict: no update ran (e.g. before ``learning_starts``)."""
        raise NotImplementedError

    def primers(self) -> list:
        """The transforms an evaluation env needs to carry the policy's state (the cores' primers)."""
        return []

    def eval_transforms(self) -> list:
        """Transforms an evaluation env applies before the primers (e.g. the frozen observation normalisation)."""
        return []

    def parameters(self) -> Iterable[torch.Tensor]:
        """The trained parameters (checked for divergence after every update)."""
        raise NotImplementedError

    def state_dict(self) -> dict:
        """Everything of the agent a resumed run needs, beside the collector (plain tensors and values)."""
        raise NotImplementedError

    def load_state_dict(self, state: dict) -> None:
        raise NotImplementedError

    def playback(self) -> tuple[dict, torch.nn.Module]:
        """``(spec, module)``: the noise-free policy a policy file holds, and the spec that rebuilds it
        (:func:`~ctrnn_torchrl.modules.agents.policy_from_spec`)."""
        raise NotImplementedError

    def describe(self) -> dict:
        """What ``metrics.json`` records of the agent beside the harness's fields (sizes, learnt settings, ...)."""
        return {}
