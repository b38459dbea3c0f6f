"""CTRNNModule is a drop-in for GRUModule in an ordinary TorchRL actor-critic (PPO) pipeline.

The pipeline is the one TorchRL's docs build around a ``GRUModule``: the
recurrent module as the shared trunk of an ``ActorValueOperator``, a
``ProbabilisticActor`` (``TanhNormal``) and a ``ValueOperator`` head, the
module's primer on the env, a ``Collector`` over a ``SerialEnv``, ``GAE`` and
``ClipPPOLoss`` evaluated in recurrent mode. Only the recurrent module differs.
"""
import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn

from torchrl.collectors import Collector
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.modules import ActorValueOperator, ProbabilisticActor, TanhNormal, ValueOperator, set_recurrent_mode
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from ctrnn_torchrl.envs import make_swingup_env
from ctrnn_torchrl.modules import CTRNNModule

torch.set_num_threads(1)

WORKERS, FRAMES = 2, 60  # 2 envs x 30 steps per batch: trials of 120 steps are cut into pieces


def make_pipeline():
    """The env with the trunk's primer, the trunk, and the actor-critic built on it."""
    torch.manual_seed(0)
    env = SerialEnv(WORKERS, make_swingup_env)
    # Where TorchRL's docs write GRUModule(input_size, hidden_size, in_key=..., out_key="embed"):
    trunk = CTRNNModule(1, 16, context_size=3, output_size=8, out_key="embed")
    env = TransformedEnv(env, trunk.make_tensordict_primer())
    spec = env.action_spec_unbatched
    actor_head = ProbabilisticActor(
        TensorDictModule(nn.Sequential(nn.Linear(8, 2), NormalParamExtractor()), ["embed"], ["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
        return_log_prob=True,
    )
    value_head = ValueOperator(nn.Linear(8, 1), in_keys=["embed"])
    model = ActorValueOperator(trunk, actor_head, value_head)
    return env, trunk, model


def test_ctrnn_trains_in_a_torchrl_ppo_pipeline():
    env, trunk, model = make_pipeline()
    actor, critic = model.get_policy_operator(), model.get_value_operator()
    advantage = GAE(gamma=0.95, lmbda=0.9, value_network=critic, shifted=True)
    loss = ClipPPOLoss(actor, critic)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    collector = Collector(env, actor, frames_per_batch=FRAMES, total_frames=3 * FRAMES)
    before = {k: v.detach().clone() for k, v in trunk.cell.named_parameters()}

    for batch in collector:
        assert batch.shape == (WORKERS, FRAMES // WORKERS)
        # The primer carried the CTRNN state from step to step, and the collector kept it.
        assert batch["recurrent_state_ctrnn"].shape == (WORKERS, FRAMES // WORKERS, trunk.cell.state_size)
        collected = batch["embed"].clone()
        with set_recurrent_mode(True):  # time is the last batch dim: whole sequences, BPTT
            advantage(batch)
            replayed = trunk(batch.exclude("embed"))["embed"]
            # Training replays exactly what acting computed, from the stored state at each sequence start.
            torch.testing.assert_close(replayed, collected, atol=1e-5, rtol=0)
            for _ in range(2):
                out = loss(batch)
                total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
                assert torch.isfinite(total)
                optim.zero_grad()
                total.backward()
                optim.step()
        collector.update_policy_weights_()
    collector.shutdown()  # closes the env too

    grads = {k: p.grad for k, p in trunk.cell.named_parameters()}
    assert all(g is not None and g.abs().sum() > 0 for k, g in grads.items() if k in ("w_in", "w_rec", "w_out"))
    moved = max((p.detach() - before[k]).abs().max() for k, p in trunk.cell.named_parameters())
    assert moved > 1e-3
