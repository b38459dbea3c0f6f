"""TorchRL's SAC with a recurrent memory (CTRNN, GRU, LSTM) on POMDPs: ``ctrnn_torchrl.recipes.sac_pomdp`` (``--help``)."""
from ctrnn_torchrl.recipes import run

if __name__ == "__main__":
    raise SystemExit(run("sac_pomdp"))
