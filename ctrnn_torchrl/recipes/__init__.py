"""The recipes: the programs behind the console scripts (``ctrnn-swingup``, ...) and ``recipes/*.py`` (the top floor).

The console scripts enter through :func:`run` (``ctrnn-ppo`` is ``ppo_main``: ``run("ppo_pomdp")``),
which imports the recipe itself: a Ctrl-C while torch is still loading ends the
command with one line and exit status 130, not a traceback.
"""
from __future__ import annotations

import importlib
import os
import sys

__all__ = ["RECIPES", "run"]

#: The console scripts and their recipes.
RECIPES = {"ctrnn-swingup": "pendulum_swingup", "ctrnn-play": "play", "ctrnn-sweep": "sweep", "ctrnn-ppo": "ppo_pomdp",
           "ctrnn-sac": "sac_pomdp", "ctrnn-gym": "gym_pomdp"}


def run(recipe: str, argv: list[str] | None = None) -> int:
    """Imports ``ctrnn_torchrl.recipes.<recipe>`` and runs its ``main(argv)``; a Ctrl-C during the import exits 130."""
    try:
        main = importlib.import_module(f"{__name__}.{recipe}").main
    except KeyboardInterrupt:
        print(f"{os.path.basename(sys.argv[0]) or recipe}: interrupted while starting (nothing was written)",
              file=sys.stderr)
        return 130
    return main(argv)


def swingup_main() -> int:
    return run("pendulum_swingup")


def play_main() -> int:
    return run("play")


def sweep_main() -> int:
    return run("sweep")


def ppo_main() -> int:
    return run("ppo_pomdp")


def sac_main() -> int:
    return run("sac_pomdp")


def gym_main() -> int:
    return run("gym_pomdp")
