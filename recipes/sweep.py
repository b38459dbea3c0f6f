"""Sweeps of seeds x settings on Ray Tune: one Tune trial (one CPU) per setting, its seeds as one batch.

The program is ``ctrnn_torchrl.recipes.sweep`` (installed as a console script too; ``--help``)."""
from ctrnn_torchrl.recipes import run

if __name__ == "__main__":
    raise SystemExit(run("sweep"))
