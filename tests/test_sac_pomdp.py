"""Recurrent SAC: the recipe end to end per core, slices within trials, the burn-in, the loss's gradients and its evaluation."""
import json

import pytest

from tests.helpers import benchmark, flags
import torch
from tensordict import TensorDict

from ctrnn_torchrl.agents import Task, plan
from ctrnn_torchrl.analysis.animation import write_swingup_gif
from ctrnn_torchrl.analysis.evaluation import evaluate_policy
from ctrnn_torchrl.data import pad_slices
from ctrnn_torchrl.modules import load_policy
from ctrnn_torchrl.modules.cores import CTRNN_DEFAULTS, core_parameters
from ctrnn_torchrl.envs.pomdp import make_task_env
from ctrnn_torchrl.objectives.recurrent_sac import RecurrentSACLoss, scan_core
from ctrnn_torchrl.recipes import sac_pomdp as sac

torch.set_num_threads(1)


def parse(argv):
    """The plan of ``ctrnn-sac ARGV`` (nothing built)."""
    return plan(sac.SACAgent, [*argv, "--out", "/tmp/ctrnn-torchrl-never"])


def build(argv, core="gru"):
    """``(plan, agent)``: the agent of ``core`` for ``ctrnn-sac ARGV``, built as a run builds it (seed 0)."""
    p = parse([*argv, "--core", core])
    torch.manual_seed(0)
    return p, sac.SACAgent(p.config, p.task, core, p.settings[core], p.units[core], 0, torch.device("cpu"))

# 3 swing-up trials, the first of random actions, each followed by 12 updates on 4 slices of 12 steps (3 of burn-in).
TINY = ["--env", "swingup", "--frames", "360", "--init-random-frames", "120", "--slices", "4", "--slice-len", "12",
        "--burn-in", "3", "--utd", "0.1", "--evals", "2", "--eval-episodes", "2", "--hidden", "8",
        "--head", "16", "--buffer", "1000"]


@pytest.mark.parametrize("core", ["ctrnn", "gru", "lstm", "mlp"])
def test_each_core_runs_end_to_end_and_writes_its_files(tmp_path, core):
    extra = ["--full-observation"] if core == "mlp" else []
    assert sac.main(["--core", core, "--out", str(tmp_path)] + TINY + extra) == 0
    m = json.loads((tmp_path / core / "seed0" / "metrics.json").read_text())
    assert m["core"] == core and m["task"] == "swingup" and m["frames"] == 360 and m["updates"] == 36
    assert [e["frames"] for e in m["evals"]] == [240, 360] and m["final_eval_return"] == m["evals"][-1]["return_mean"]
    assert m["evals"][-1]["return_std"] == pytest.approx(0.0, abs=1e-4)  # from rest, noise-free: one trial
    assert [c["frames"] for c in m["balance_checks"]] == [120, 240, 360]
    assert m["first_balance_trial"] is None or m["first_balance_trial"] in (1, 2, 3)
    assert (m["first_balance_wall_s"] is None) == (m["first_balance_trial"] is None)
    assert isinstance(m["robust_balance"], bool) and m["steps_per_s"] > 0
    assert m["core_parameters"] > 0 and m["full_observation"] == (core == "mlp")
    assert m["burn_in"] == (0 if core == "mlp" else 3)  # no state to warm in an MLP: every step of a slice counts
    assert list((tmp_path / core / "seed0" / "logs").rglob("loss_qvalue.csv"))
    summary = (tmp_path / "summary.md").read_text()
    assert f"| {core} | 1 |" in summary and "robust (20 s), per seed |" in summary
    assert summary.split(f"| {core} | 1 |")[1].split("\n")[0].endswith(f" {'yes' if m['robust_balance'] else 'no'} |")
    # policy.pt: load_policy rebuilds the actor, and it acts as it did at the end of training
    policy = load_policy(tmp_path / core / "seed0" / "policy.pt")
    config = policy.metadata["config"]
    assert policy.metadata["seed"] == 0 and config == {"full_observation": core == "mlp", "radians": True, "last_action": False}
    ev = evaluate_policy("swingup", policy, primers=sac.primers(policy), episodes=1, **config)
    assert ev["returns"][0] == pytest.approx(m["final_eval_return"], abs=1e-4)
    if core == "ctrnn":  # what recipes/play.py draws: the run, with the memory unit nearest the hidden speed
        out = write_swingup_gif(policy, tmp_path / "play.gif", seconds=1.0)
        assert out["steps"] == 20 and (tmp_path / "play.gif").read_bytes()[:6] == b"GIF89a"
        assert out["context_unit"] is not None


def _slices(core="gru", burn_in=3, S=4, L=10):
    _, agent = build(["--env", "swingup", "--hidden", "8", "--head", "16", "--slices", str(S), "--slice-len", str(L),
                      "--burn-in", str(burn_in)], core)
    loss = RecurrentSACLoss(agent.head, agent.qvalue, actor_core=agent.actor_core, critic_core=agent.critic_core,
                            burn_in=burn_in, loss_function="l2")
    loss.make_value_estimator(gamma=0.98)
    obs = torch.rand(S, L + 1, 1)
    batch = TensorDict({"observation": obs[:, :-1], "action": torch.rand(S, L, 1) * 4 - 2,
                        "is_init": torch.zeros(S, L, 1, dtype=torch.bool),
                        "next": {"observation": obs[:, 1:], "reward": torch.rand(S, L, 1),
                                 "done": torch.zeros(S, L, 1, dtype=torch.bool),
                                 "terminated": torch.zeros(S, L, 1, dtype=torch.bool),
                                 "is_init": torch.zeros(S, L, 1, dtype=torch.bool)}}, [S, L])
    return agent, loss, batch


@pytest.mark.parametrize("core", ["ctrnn", "gru", "lstm"])
def test_burn_in_steps_carry_no_gradient_into_the_losses(core):
    torch.manual_seed(1)
    _, loss, batch = _slices(core)
    # the L + 1 observations of each slice (its steps' and the last next one) as one leaf: o_t and next o_t share it
    obs = torch.cat([batch["observation"], batch["next", "observation"][:, -1:]], 1).requires_grad_(True)
    batch["observation"], batch["next", "observation"] = obs[:, :-1], obs[:, 1:]
    out = loss(batch)
    total = out["loss_actor"] + out["loss_qvalue"]
    (grad,) = torch.autograd.grad(total, obs)
    assert grad[:, :3].abs().max() == 0 and grad[:, 3:].abs().max() > 0
    # the burn-in's actions and rewards are not in the losses at all; its observations only warm the state
    other = batch.clone()
    other["action"][:, :3] = 0.0
    other["next", "reward"][:, :3] = 5.0
    torch.manual_seed(2)
    a = loss(batch.detach())
    torch.manual_seed(2)
    b = loss(other.detach())
    for key in ("loss_actor", "loss_qvalue", "loss_alpha"):
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    warmed = batch.detach().clone()
    warmed["observation"][:, 0] += 0.5
    torch.manual_seed(2)
    assert not torch.equal(loss(warmed)["loss_qvalue"], a["loss_qvalue"])


@pytest.mark.parametrize("core", ["ctrnn", "gru", "lstm"])
def test_one_pass_over_a_slice_gives_the_burn_in_split_features(core):
    # the loss's target runs each slice once (no gradient to keep out of the burn-in): the same numbers as the split,
    # up to rounding: the CTRNN's input drive is one matmul over every step of a call, which a CPU's BLAS may block
    # differently for 10 steps than for 2 and 8 (bit for bit on AVX2 machines; 1 ulp on one step of 9 seen with AVX-512)
    _, loss, _ = _slices(core, burn_in=2, S=3, L=10)
    flat = torch.cat([_trials([10, 4, 10])[i] for i in [range(0, 10), range(10, 14), range(14, 24)]])
    for batch in (pad_slices(flat, 3, 10), _slices(core, burn_in=2, S=3, L=10)[2]):
        seq = loss._sequence(batch)
        with torch.no_grad():
            split, whole = scan_core(loss.critic_core, seq, 2), scan_core(loss.critic_core, seq)
        assert split.shape[1] == whole.shape[1] - 2 == 9
        torch.testing.assert_close(whole[:, 2:], split, rtol=1e-6, atol=1e-6)
        assert not torch.allclose(whole[:, :9], split, rtol=1e-3, atol=1e-3)  # the burn-in's steps are not the split's


@pytest.mark.parametrize("core", ["ctrnn", "gru"])
def test_a_forward_leaves_the_target_core_a_separate_detached_copy(core):
    # tensordict 0.14's to_module turned the target TensorDict's entries into Parameters on leaving
    _, loss, batch = _slices(core, burn_in=0)
    before = loss.target_critic_core_params.clone()
    with torch.no_grad():
        loss.critic_core_params.apply(lambda p: p.add_(1.0))
    loss(batch)
    target = loss.target_critic_core_params
    assert not any(v.requires_grad for v in target.values(True, True))
    assert (target == before).all()


def test_the_actor_loss_does_not_train_the_critic_core_and_the_target_core_soft_updates():
    from torchrl.objectives import SoftUpdate

    _, loss, batch = _slices("gru", burn_in=0)
    out = loss(batch)
    critic = list(loss.critic_core_params.values(True, True))
    grads = torch.autograd.grad(out["loss_actor"], critic, allow_unused=True)
    assert all(g is None or g.abs().max() == 0 for g in grads)
    grads = torch.autograd.grad(out["loss_qvalue"], critic, allow_unused=True)
    assert any(g is not None and g.abs().max() > 0 for g in grads)
    updater = SoftUpdate(loss, tau=0.5)
    target = [t.clone() for t in loss.target_critic_core_params.values(True, True)]
    with torch.no_grad():
        for p in critic:
            p.add_(1.0)
    updater.step()
    for old, new, p in zip(target, loss.target_critic_core_params.values(True, True), critic):
        torch.testing.assert_close(new, 0.5 * old + 0.5 * p)


def test_sampled_slices_never_cross_a_trial_boundary():
    _, agent = build(flags(TINY, slices=32, slice_len=40, buffer=2000))
    buffer = agent.buffer
    env = make_task_env("swingup", 1, seed=0)
    from torchrl.collectors import Collector

    collector = Collector(env, None, frames_per_batch=100, total_frames=1000)  # random actions; trials of 120 steps
    for batch in collector:
        buffer.extend(batch.reshape(-1))
    collector.shutdown()
    sample = agent.sample()
    assert sample.shape == (32, 40) and sample["collector", "mask"].all()  # trials of 120 steps: no slice cut short
    traj = sample["collector", "traj_ids"]
    assert (traj == traj[:, :1]).all()  # one trajectory per slice
    steps = sample["step_count"].squeeze(-1)
    assert ((steps[:, 1:] - steps[:, :-1]) == 1).all()  # consecutive steps of it
    assert not sample["next", "done"][:, :-1].any()  # a trial's end can only close a slice


@pytest.mark.parametrize("core", ["ctrnn", "lstm"])
def test_evaluation_is_deterministic_with_the_state_reset(core):
    p, agent = build(["--env-id", "Pendulum-v1", "--hidden", "8", "--head", "16"], core)
    policy = agent.policy

    def evaluate(n):
        return p.task.evaluate(policy, primers=sac.primers(policy), episodes=n)

    assert evaluate(3) == evaluate(3)
    assert evaluate(2)["returns"] == evaluate(3)["returns"][:2]


def test_cli_errors_exit_2_before_any_folder(tmp_path, capsys):
    out = tmp_path / "run"
    for argv, needle in ((["--core", "rnn"], "--core"), (["--burn-in", "40", "--slice-len", "40"], "--burn-in"),
                         (["--hide", "9"], "--hide"), (["--env", "swingup", "--hide", "0"], "--hide"),
                         (["--full-observation", "--hide", "2"], "--full-observation"), (["--utd", "0"], "--utd"),
                         (["--buffer", "10"], "--buffer"), (["--radians"], "--radians")):
        with pytest.raises(SystemExit) as exc:
            sac.main(argv + ["--out", str(out)])
        assert exc.value.code == 2, argv
        assert needle in capsys.readouterr().err, argv
        assert not out.exists()


def test_the_target_entropy_is_sb3s_on_the_action_box_unless_given():
    # sb3 aims at -dim(A) on [-1, 1]; TanhNormal on [-2, 2] scores log 2 nats more for the same squashed Gaussian
    from torchrl.data import Bounded
    from torchrl.modules import TanhNormal
    assert sac.sb3_target_entropy(Bounded(-2.0, 2.0, shape=(1,))) == pytest.approx(-1 + torch.log(torch.tensor(2.0)).item())
    assert sac.sb3_target_entropy(Bounded(-1.0, 1.0, shape=(3,))) == pytest.approx(-3.0)
    torch.manual_seed(0)
    wide, unit = (TanhNormal(torch.zeros(4000, 1), torch.ones(4000, 1), low=-h, high=h) for h in (2.0, 1.0))
    x = wide.rsample()
    assert (-wide.log_prob(x)).mean() - (-unit.log_prob(x / 2)).mean() == pytest.approx(torch.log(torch.tensor(2.0)).item(), abs=1e-4)
    agent, loss, _ = _slices()
    assert loss.target_entropy.item() == pytest.approx(-1.0)  # SACLoss's "auto": the default the recipe replaces


def test_a_run_records_the_target_entropy_it_aimed_at_and_the_alpha_it_started_from(tmp_path):
    assert sac.main(["--core", "mlp", "--full-observation", "--out", str(tmp_path), "--target-entropy", "-2.5",
                     "--alpha-init", "0.01"] + TINY) == 0
    m = json.loads((tmp_path / "mlp" / "seed0" / "metrics.json").read_text())
    assert m["target_entropy"] == -2.5 and m["settings"]["alpha_init"] == 0.01
    alpha = (tmp_path / "mlp" / "seed0" / "logs" / "sac" / "scalars" / "alpha.csv").read_text().split()[0]
    assert float(alpha.split(",")[1]) == pytest.approx(0.01, rel=0.05)  # after the first round of updates
    _, agent = build(["--env", "swingup", "--alpha-init", "0.05"])
    assert agent.loss.log_alpha.exp().item() == pytest.approx(0.05)
    for bad in ("0", "-1", "nan"):
        with pytest.raises(SystemExit):
            parse(["--env", "swingup", "--alpha-init", bad])


def _trials(lengths, terminated_last=True):
    """Trials of ``lengths`` steps in order, as a collector stores them (observation = trial + step / 1000)."""
    obs = torch.cat([torch.arange(n).float() / 1000 + i for i, n in enumerate(lengths)]).unsqueeze(-1)
    ends = torch.zeros(len(obs), 1, dtype=torch.bool)
    ends[torch.tensor(lengths).cumsum(0) - 1] = True
    terminated = ends.clone()
    if not terminated_last:
        terminated[-1] = False
    init = torch.zeros_like(ends)
    init[torch.cat([torch.zeros(1, dtype=torch.long), torch.tensor(lengths).cumsum(0)[:-1]])] = True
    return TensorDict({"observation": obs, "action": torch.rand(len(obs), 1) * 4 - 2, "is_init": init,
                       "next": {"observation": obs + 1e-3, "reward": torch.rand(len(obs), 1), "done": ends,
                                "terminated": terminated, "is_init": torch.zeros_like(ends)}}, [len(obs)])


def test_trials_cut_short_are_replayed_whole_and_padded():
    # an over-rotated trial ends early; strict slices never drew it, so its failure was never in a loss
    _, agent = build(flags(TINY, slices=64, slice_len=120, burn_in=0, buffer=8000), "ctrnn")
    buffer = agent.buffer
    buffer.extend(_trials([120, 50, 120, 30]))
    torch.manual_seed(0)
    sample = agent.sample()
    mask, first = sample["collector", "mask"], sample["observation"][:, 0, 0]
    assert sample.shape == (64, 120) and set(first.tolist()) == {0.0, 1.0, 2.0, 3.0}  # whole trials from step 0
    lengths = {0.0: 120, 1.0: 50, 2.0: 120, 3.0: 30}
    assert mask.sum(-1).tolist() == [lengths[f] for f in first.tolist()]
    short = first == 1.0
    assert sample["next", "terminated"][short, 49].all() and not mask[short, 50:].any()  # the padding out of the mask
    real = sample["observation"][short][mask[short]].reshape(-1, 50, 1)
    assert torch.equal(real, buffer[:].get("observation")[120:170].expand(len(real), 50, 1))  # the whole trial, in order


@pytest.mark.skipif(not sac.BATCH_TIME, reason="torchrl 0.14's sampler has one layout, flat")
@pytest.mark.filterwarnings("ignore:SliceSampler returned a short flat batch")
def test_the_samplers_padded_layout_gives_the_losses_of_pad_slices():
    # torchrl >= 0.15 pads a short slice by its last step repeated, pad_slices (torchrl 0.14) by zeros:
    # the same slices, the same losses
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.data.replay_buffers.samplers import SliceSampler

    agent, loss, _ = _slices("ctrnn", burn_in=4, S=8, L=32)
    data = _trials([120, 20, 120, 7, 60])
    flat = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=256,
                                  sampler=SliceSampler(slice_len=32, end_key=("next", "done"), strict_length=False))
    batch_time = agent.buffer
    flat.extend(data)
    batch_time.extend(data)
    padded = 0
    for seed in range(4):
        torch.manual_seed(seed)
        a = pad_slices(flat.sample(), 8, 32)
        torch.manual_seed(seed)
        b = agent.sample()
        padded += int((~b["collector", "mask"]).any())
        assert torch.equal(a["collector", "mask"], b["collector", "mask"])
        torch.manual_seed(3)
        la = loss(a)
        torch.manual_seed(3)
        lb = loss(b)
        for key in ("loss_actor", "loss_qvalue", "loss_alpha"):
            assert torch.equal(la[key], lb[key]), key
    assert padded


def test_the_loss_reads_the_real_steps_of_padded_slices_only():
    _, loss, _ = _slices("ctrnn", burn_in=2, S=3, L=10)
    flat = torch.cat([_trials([10, 4, 10])[i] for i in [range(0, 10), range(10, 14), range(14, 24)]])
    batch = pad_slices(flat, 3, 10)
    assert batch["collector", "mask"].sum(-1).tolist() == [10, 4, 10]
    other = batch.clone()
    for key in ("observation", ("next", "observation"), "action", ("next", "reward")):
        other[key][1, 4:] = torch.randn_like(other[key][1, 4:]) * 9  # what lies in the padding
    torch.manual_seed(3)
    a = loss(batch)
    torch.manual_seed(3)
    b = loss(other)
    for key in ("loss_actor", "loss_qvalue", "loss_alpha"):
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    # the short slice's last real step bootstraps from its own next observation, not from the padding after it
    cut = batch.clone()
    cut["next", "terminated"][1, 3] = False  # as if truncated: its next observation counts
    other = cut.clone()
    other["next", "observation"][1, 3] += 1.0
    torch.manual_seed(3)
    c = loss(cut)["loss_qvalue"]
    torch.manual_seed(3)
    assert not torch.equal(loss(other)["loss_qvalue"], c)
    with pytest.raises(ValueError, match="no real step"):
        loss(batch[1:2].clone().set(("collector", "mask"), torch.zeros(1, 10, dtype=torch.bool)))
    with pytest.raises(ValueError, match="expected 2 slices"):
        pad_slices(flat, 2, 10)


def test_the_heads_can_read_the_observation_beside_the_memory(tmp_path):
    _, agent = build(["--env", "swingup", "--hidden", "8", "--head", "16", "--obs-to-heads"], "ctrnn")
    assert "observation" in agent.head.in_keys and agent.qvalue.in_keys == ["q_embed", "observation", "action"]
    assert agent.qvalue.module.net[0].in_features == 8 + 1 + 1 and agent.spec["obs_to_heads"] is True
    assert not parse(["--env", "swingup"]).config.obs_to_heads  # the task's default: the features alone
    assert sac.main(["--core", "ctrnn", "--out", str(tmp_path), "--obs-to-heads"] + TINY) == 0
    m = json.loads((tmp_path / "ctrnn" / "seed0" / "metrics.json").read_text())
    assert m["settings"]["obs_to_heads"] is True
    policy = load_policy(tmp_path / "ctrnn" / "seed0" / "policy.pt")  # rebuilt with the skip from its spec
    ev = evaluate_policy("swingup", policy, primers=sac.primers(policy), episodes=1, **policy.metadata["config"])
    assert ev["returns"][0] == pytest.approx(m["final_eval_return"], abs=1e-4)


def test_the_update_benchmark_prices_each_configuration(capsys):
    bench = benchmark("sac_update")
    assert bench.main(["--configs", "ctrnn:16", "mlp:16", "--updates", "1", "--utd", "1", "0.5",
                       "--extra", "--hidden", "8", "--slices", "2", "--slice-len", "12", "--burn-in", "3"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ctrnn:16") or line.startswith("| mlp:16")]
    assert len(rows) == 2 and rows[0].endswith("| 1.00 |")
    # a named command line: its own utd and envs priced; a second core in one configuration refused
    small = "--hidden 8 --head 16 --slices 2 --slice-len 12 --burn-in 3"
    assert bench.main(["--config", "today", f"--core ctrnn {small}", "--config", "fast",
                       f"--core ctrnn {small} --num-envs 2 --frames-per-batch 240 --utd 0.25", "--updates", "1"]) == 0
    rows = [line.split(" | ") for line in capsys.readouterr().out.splitlines() if line.startswith("| fast")]
    assert len(rows) == 1 and rows[0][3].endswith("(0.25)")
    with pytest.raises(SystemExit, match="one core"):
        bench.main(["--config", "two", f"--core ctrnn gru {small}", "--updates", "1"])


def test_the_cores_can_read_the_last_action_and_the_policy_file_keeps_it(tmp_path):
    from ctrnn_torchrl.envs.transforms import LastAction

    if LastAction is None:
        with pytest.raises(SystemExit) as err:
            parse(["--env", "swingup", "--last-action"])
        assert err.value.code == 2
        return
    assert not parse(["--env", "swingup"]).task.last_action  # off unless asked
    assert sac.main(["--core", "ctrnn", "--out", str(tmp_path), "--last-action"] + TINY) == 0
    m = json.loads((tmp_path / "ctrnn" / "seed0" / "metrics.json").read_text())
    assert m["settings"]["task"]["last_action"] is True
    policy = load_policy(tmp_path / "ctrnn" / "seed0" / "policy.pt")
    assert policy.metadata["config"]["last_action"] is True and policy[0].in_keys[0] == "observation"
    assert policy.metadata["config"] == {"full_observation": False, "radians": True, "last_action": True}
    ev = evaluate_policy("swingup", policy, primers=sac.primers(policy), episodes=1, **policy.metadata["config"])
    assert ev["returns"][0] == pytest.approx(m["final_eval_return"], abs=1e-4)
    scores = write_swingup_gif(policy, tmp_path / "play.gif", seconds=6)  # play's env adds the last action too
    assert (tmp_path / "play.gif").exists() and scores["return"] == pytest.approx(ev["returns"][0], abs=1e-4)


def test_collection_can_correlate_the_policys_noise_in_time(tmp_path):
    from ctrnn_torchrl.modules import OUTanhNormalSample
    from tensordict.nn import TensorDictSequential

    _, agent = build(["--env", "swingup", "--hidden", "8", "--head", "16"])
    env = make_task_env("swingup", 2, seed=0, radians=True)
    actor = agent.policy
    collect = TensorDictSequential(actor, OUTanhNormalSample(-2.0, 2.0, correlation_steps=6.0))
    for p in sac.primers(collect):  # the actor core's state and the noise's
        env.append_transform(p)
    roll = env.rollout(130, collect, break_when_any_done=False)
    eps, nxt, init = roll["ou_eps"], roll["next", "ou_eps"], roll["is_init"].squeeze(-1)
    assert torch.equal(eps[:, 1:][~init[:, 1:]], nxt[:, :-1][~init[:, 1:]])  # carried from step to step
    assert init[:, 120].all() and (eps[:, 120] == 0).all()  # the primer's zero at a reset, then a fresh draw
    lag1 = torch.corrcoef(torch.stack([nxt[:, 1:120].flatten(), nxt[:, :119].flatten()]))[0, 1]
    assert lag1 > 0.6  # exp(-1/6) = 0.85; white noise ~0
    with pytest.raises(SystemExit):
        parse(["--env", "swingup", "--explore-correlation", "-1"])
    assert parse(["--env", "swingup"]).config.explore_correlation == 5.0  # the swing-up's default
    assert parse(["--env-id", "Pendulum-v1"]).config.explore_correlation == 0.0  # white: TorchRL's own sampling
    assert sac.main(["--core", "ctrnn", "--out", str(tmp_path), "--explore-correlation", "5"] + TINY) == 0
    m = json.loads((tmp_path / "ctrnn" / "seed0" / "metrics.json").read_text())
    assert m["settings"]["explore_correlation"] == 5.0 and m["frames"] == 360


def test_the_swingup_keeps_the_last_policy_that_held_the_20s_test(tmp_path, monkeypatch):
    # the second trial's check "balances" and its 20 s test passes; the final weights fail the test
    real_evaluate, calls, robust = Task.evaluate, [], iter([True, False])

    def evaluate(self, policy, *, episodes, **kw):
        out = real_evaluate(self, policy, episodes=episodes, **kw)
        if episodes == 1:
            calls.append(1)
            out["balanced"] = [len(calls) == 2]
        return out

    monkeypatch.setattr(Task, "evaluate", evaluate)
    monkeypatch.setattr(Task, "robust", lambda self, policy, **kw: next(robust))
    assert sac.main(["--core", "gru", "--out", str(tmp_path)] + TINY) == 0
    m = json.loads((tmp_path / "gru" / "seed0" / "metrics.json").read_text())
    assert m["first_balance_trial"] == 2 and m["kept_trial"] == 2
    assert m["robust_balance"] is True and m["final_robust_balance"] is False
    assert [c.get("robust", False) for c in m["balance_checks"]] == [False, True, False]
    policy = load_policy(tmp_path / "gru" / "seed0" / "policy.pt")  # the weights of trial 2's check, not the last
    assert policy.metadata["trials"] == 2 and policy.metadata["frames"] == 240
    ev = evaluate_policy("swingup", policy, primers=sac.primers(policy), episodes=1, **policy.metadata["config"])
    assert ev["returns"][0] == pytest.approx(m["balance_checks"][1]["return"], rel=1e-4, abs=0)
    assert ev["returns"][0] != pytest.approx(m["final_eval_return"], rel=1e-2, abs=0)
    assert parse(["--env", "swingup"]).config.keep and not parse(["--env-id", "Pendulum-v1"]).config.keep
    with pytest.raises(SystemExit):
        parse(["--env-id", "Pendulum-v1", "--keep"])


def test_the_swingups_and_pendulums_ctrnn_centres_its_features_unless_set_otherwise():
    def ctrnn(*argv):
        return parse(argv).settings["ctrnn"]

    assert ctrnn("--env", "swingup")["centred"]  # the task's default
    assert not ctrnn("--env", "swingup", "--set", "centred=False")["centred"]  # --set overrides it
    swingup = {**CTRNN_DEFAULTS, "centred": True, "psi": 8.0}  # the swing-up's own
    assert ctrnn("--env", "swingup", "--set", "tau=3") == {**swingup, "tau": 3.0}
    assert ctrnn("--env", "swingup", "--set", "psi=4") == {**swingup, "psi": 4.0}
    pendulum = parse(["--env-id", "Pendulum-v1"])  # Pendulum's own: the PPO recipe's CTRNN, gamma 0.9
    assert pendulum.settings["ctrnn"] == {**CTRNN_DEFAULTS, "centred": True, "psi": 8.0} and pendulum.config.gamma == 0.9
    overridden = parse(["--env-id", "Pendulum-v1", "--gamma", "0.99", "--set", "psi=4"])  # flags win
    assert overridden.config.gamma == 0.99
    assert overridden.settings["ctrnn"] == {**CTRNN_DEFAULTS, "centred": True, "psi": 4.0}
    assert not ctrnn("--env-id", "MountainCarContinuous-v0")["centred"]  # elsewhere CTRNN_DEFAULTS'
    _, agent = build(["--env", "swingup", "--hidden", "8", "--head", "16"], "ctrnn")
    assert agent.actor_core.centred and agent.critic_core.centred and agent.spec["settings"]["centred"]


def test_the_swingups_ctrnn_has_the_grus_parameters_at_80_units_unless_hidden_is_given():
    p = parse(["--env", "swingup", "--core", "ctrnn", "gru", "lstm"])
    assert (p.config.hidden, p.units) == (64, {"ctrnn": 80, "gru": 64, "lstm": 64})
    assert parse(["--env", "swingup", "--core", "ctrnn", "--hidden", "64"]).units == {"ctrnn": 64}  # --hidden wins
    assert parse(["--env-id", "Pendulum-v1", "--core", "ctrnn"]).units == {"ctrnn": 64}  # the swing-up's alone
    # the two cores' parameters within 2% of the GRU's
    n = {kind: core_parameters([a.actor_core, a.critic_core])
         for kind in ("ctrnn", "gru") for a in [build(["--env", "swingup", "--head", "16"], kind)[1]]}
    assert abs(n["ctrnn"] - n["gru"]) / n["gru"] < 0.02, n


def test_several_swingups_at_once_replay_slices_that_never_cross_an_episode_or_an_env():
    """--num-envs 3: each batch stores env after env, so an episode that runs on past a batch (its trial cut short
    by an over-rotation, the next one begun) lies in two runs; a slice stays within one run of one trajectory."""
    _, agent = build(flags(TINY, num_envs=3, frames_per_batch=360, slices=64, slice_len=40, buffer=4000))
    assert agent.collector.env.batch_size == (3,)
    batch = next(iter(agent.collector))
    agent.collector.shutdown()
    assert batch.shape == (3, 120) and "traj_ids" in batch["collector"].keys()

    def run(traj, first_step, n, ends):
        done = torch.zeros(n, 1, dtype=torch.bool)
        done[-1] = ends
        return TensorDict({"observation": torch.rand(n, 1), "action": torch.rand(n, 1), "step_count": torch.arange(
            first_step, first_step + n).unsqueeze(-1), "is_init": torch.zeros(n, 1, dtype=torch.bool),
            "collector": {"traj_ids": torch.full((n,), traj)},
            "next": {"observation": torch.rand(n, 1), "reward": torch.rand(n, 1), "done": done,
                     "terminated": done.clone(), "is_init": torch.zeros(n, 1, dtype=torch.bool)}}, [n])

    # batch 0: env 0 over-rotates at step 50, its next trial (traj 3) begins; envs 1, 2 whole trials
    # batch 1: env 0's traj 3 runs on (steps 70-119 of it), then traj 4; env 1 and 2 new trials
    layout = [run(0, 0, 50, True), run(3, 0, 70, False), run(1, 0, 120, True), run(2, 0, 120, True),
              run(3, 70, 50, True), run(4, 0, 70, False), run(5, 0, 120, True), run(6, 0, 120, True)]
    agent.buffer.extend(torch.cat(layout))
    for seed in range(5):
        torch.manual_seed(seed)
        sample = agent.sample()
        mask = sample["collector", "mask"]
        traj, steps = sample["collector", "traj_ids"], sample["step_count"].squeeze(-1)
        for k in range(sample.shape[0]):
            real = mask[k]
            assert (traj[k][real] == traj[k][real][0]).all()  # one trajectory
            assert ((steps[k][real][1:] - steps[k][real][:-1]) == 1).all()  # its consecutive steps, one run
            assert not sample["next", "done"][k][real][:-1].any()  # an episode's end can only close a slice


def test_a_run_collects_from_several_envs_and_counts_every_envs_steps(tmp_path):
    assert sac.main(["--core", "gru", "--out", str(tmp_path), "--num-envs", "2"] +
                    flags(TINY, frames_per_batch=240, frames=720, init_random_frames=240)) == 0
    m = json.loads((tmp_path / "gru" / "seed0" / "metrics.json").read_text())
    assert m["frames"] == 720 and m["updates"] == 72  # utd 0.1 x 240 steps a batch (every env's)
    with pytest.raises(SystemExit):
        parse(["--env", "swingup", "--num-envs", "7"])  # 120 steps a batch do not split into 7 envs
