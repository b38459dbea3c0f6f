"""Reproduce Arie et al. (2007): a CTRNN actor-critic learns the pendulum swing-up from the angle alone.

The program is ``ctrnn_torchrl.recipes.pendulum_swingup`` (installed as a console script too; ``--help``)."""
from ctrnn_torchrl.recipes import run

if __name__ == "__main__":
    raise SystemExit(run("pendulum_swingup"))
