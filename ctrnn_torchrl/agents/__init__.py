"""Standard agents with a memory core (PPO, SAC, yours) on one harness: the run lifecycle of the swing-up learners.

:class:`Agent` is what an agent is (its env, networks, losses and collector for
one core and one seed, and its update); :class:`AgentRun` runs one in a folder
(checkpoints, resumes, refusals, signals, evaluation, logs, outputs); :func:`main`
is the command line of an agent, ``ctrnn-ppo`` and ``ctrnn-sac`` among them.
"""
from .base import Agent, AgentConfig, Task, collector_devices, setting
from .cli import main, plan
from .run import DIVERGENCE_BOUND, AgentRun

__all__ = ["Agent", "AgentConfig", "AgentRun", "DIVERGENCE_BOUND", "Task", "collector_devices", "main", "plan", "setting"]
