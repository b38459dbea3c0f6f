"""Watch a trained controller: run a saved CTRNN policy noise-free from rest and write it as an animated GIF.

The program is ``ctrnn_torchrl.recipes.play`` (installed as a console script too; ``--help``)."""
from ctrnn_torchrl.recipes import run

if __name__ == "__main__":
    raise SystemExit(run("play"))
