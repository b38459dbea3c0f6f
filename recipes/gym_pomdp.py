"""Train the CTRNN actor-critic on a Gymnasium task with part of the observation hidden.

The program is ``ctrnn_torchrl.recipes.gym_pomdp`` (installed as a console script too; ``--help``)."""
from ctrnn_torchrl.recipes import run

if __name__ == "__main__":
    raise SystemExit(run("gym_pomdp"))
