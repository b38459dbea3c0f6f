"""TorchRL's recurrent PPO with a CTRNN, GRU or LSTM core on POMDPs: ``ctrnn_torchrl.recipes.ppo_pomdp`` (``--help``)."""
from ctrnn_torchrl.recipes import run

if __name__ == "__main__":
    raise SystemExit(run("ppo_pomdp"))
