"""The recurrent PPO recipe: it runs end to end for every core and task kind, and its evaluation is sound."""
import json
import math
from pathlib import Path

import pytest
import torch

from ctrnn_torchrl.agents import plan
from ctrnn_torchrl.envs.pomdp import episode_steps, make_task_env
from ctrnn_torchrl.modules.cores import core_parameters
from ctrnn_torchrl.recipes import ppo_pomdp as ppo

torch.set_num_threads(1)


def parse(argv):
    """The plan of ``ctrnn-ppo ARGV`` (nothing built)."""
    return plan(ppo.PPOAgent, [*argv, "--out", "/tmp/ctrnn-torchrl-never"])

# Two batches of 2 envs x 100 steps, minibatches of 100 steps in chunks of 50; tiny networks.
TINY = ["--num-envs", "2", "--steps", "100", "--batch-size", "100", "--seq-len", "50", "--frames", "400",
        "--epochs", "2", "--evals", "2", "--eval-episodes", "3", "--hidden", "8", "--head", "8"]


def _check_run(out: Path, cores, seeds, frames=400):
    for core in cores:
        for seed in seeds:
            m = json.loads((out / core / f"seed{seed}" / "metrics.json").read_text())
            assert m["core"] == core and m["seed"] == seed and m["frames"] == frames
            assert [e["frames"] for e in m["evals"]] == [frames // 2, frames]
            assert m["final_eval_return"] == m["evals"][-1]["return_mean"]
            assert all(math.isfinite(e["return_mean"]) and e["return_std"] >= 0 for e in m["evals"])
            # each episode's return, in the order of the starts, so a low mean can be traced to its starts
            assert all(len(e["returns"]) == m["final_eval_episodes"] for e in m["evals"])
            assert m["final_eval_return"] == pytest.approx(sum(m["evals"][-1]["returns"]) / m["final_eval_episodes"])
            assert m["steps_per_s"] > 0 and m["wall_s"] > 0 and m["core_parameters"] > 0
            assert list((out / core / f"seed{seed}" / "logs").rglob("loss_objective.csv"))
    summary = (out / "summary.md").read_text()
    for core in cores:
        assert f"| {core} | {len(seeds)} |" in summary
    assert (out / "learning_curve.png").stat().st_size > 1000
    return summary


def test_all_cores_on_pendulum_without_velocity(tmp_path):
    assert ppo.main(["--core", "ctrnn", "gru", "lstm", "--seeds", "0", "--out", str(tmp_path)] + TINY) == 0
    _check_run(tmp_path, ["ctrnn", "gru", "lstm"], [0])
    m = json.loads((tmp_path / "ctrnn" / "seed0" / "metrics.json").read_text())
    assert m["task"] == "Pendulum-v1" and m["hidden"] == [2]
    # Pendulum-v1's per-step reward lies in [-16.27, 0]: 200-step returns in [-3255, 0].
    assert all(-3255 <= e["return_mean"] <= 0 for e in m["evals"])
    # The same hidden budget: H recurrent units each; the LSTM's four gates cost the most parameters.
    params = {c: json.loads((tmp_path / c / "seed0" / "metrics.json").read_text())["core_parameters"]
              for c in ("ctrnn", "gru", "lstm")}
    assert params["ctrnn"] < params["gru"] < params["lstm"]
    # --report rebuilds the summary and the figure from the metrics files alone.
    summary = (tmp_path / "summary.md").read_text()
    (tmp_path / "summary.md").unlink()
    (tmp_path / "learning_curve.png").unlink()
    assert ppo.main(["--report", str(tmp_path)]) == 0
    assert (tmp_path / "summary.md").read_text() == summary
    assert (tmp_path / "learning_curve.png").exists()


def test_discrete_actions_and_learnt_tau_on_cartpole(tmp_path):
    base = ["--env-id", "CartPole-v1", "--core", "ctrnn", "--set", "learn_tau=True", "tau=3"] + TINY
    assert ppo.main(base + ["--seeds", "0-1", "--out", str(tmp_path)]) == 0
    _check_run(tmp_path, ["ctrnn"], [0, 1])
    m0, m1 = (json.loads((tmp_path / "ctrnn" / f"seed{s}" / "metrics.json").read_text()) for s in (0, 1))
    assert m0["hidden"] == [1, 3]
    assert all(1 <= e["return_mean"] <= 500 for e in m0["evals"])
    # tau was learnt: it moved away from 3, per unit, in both cores.
    taus = torch.tensor([r["tau"] for r in m0["core_report"]])
    assert taus.shape == (2, 8) and (taus - 3).abs().max() > 1e-4 and (taus > 1).all()
    assert m0["evals"] != m1["evals"] or m0["core_report"] != m1["core_report"]  # the seeds differ
    # A seed repeats: the same command gives the same evaluations and the same learnt tau.
    again = tmp_path / "again"
    assert ppo.main(base + ["--seeds", "0", "--out", str(again)]) == 0
    m0_again = json.loads((again / "ctrnn" / "seed0" / "metrics.json").read_text())
    assert m0_again["evals"] == m0["evals"] and m0_again["core_report"] == m0["core_report"]


def test_swingup_reports_the_balance_test(tmp_path):
    argv = ["--env", "swingup", "--core", "gru", "--num-envs", "2", "--steps", "120", "--batch-size", "120",
            "--seq-len", "120", "--frames", "480", "--epochs", "1", "--evals", "1", "--eval-episodes", "2",
            "--hidden", "8", "--head", "8", "--out", str(tmp_path)]
    assert ppo.main(argv) == 0
    m = json.loads((tmp_path / "gru" / "seed0" / "metrics.json").read_text())
    assert m["task"] == "swingup" and m["frames"] == 480
    assert [c["frames"] for c in m["balance_checks"]] == [240, 480]
    assert m["first_balance_steps"] is None or m["first_balance_steps"] in (240, 480)
    assert m["robust_balance"] in (True, False) and m["kept_trial"] == 4
    # The swing-up is deterministic from rest: every noise-free trial is the same.
    assert m["evals"][0]["return_std"] == pytest.approx(0.0, abs=1e-4)
    assert 0 <= m["final_eval_return"] <= 120 or m["final_eval_return"] < 0  # r in [0, 1], -1 on over-rotation
    assert "first balance" in (tmp_path / "summary.md").read_text()


def _agent(core, env_id="CartPole-v1", extra=()):
    """``(plan, agent)``: the agent of ``core`` built as a run builds it (seed 0), its env the collector's."""
    p = parse(["--env-id", env_id, "--core", core, "--hidden", "8", "--head", "8", *extra])
    torch.manual_seed(0)
    return p, ppo.PPOAgent(p.config, p.task, core, p.settings[core], p.units[core], 0, torch.device("cpu"))


@pytest.mark.parametrize("core", ["ctrnn", "lstm"])
def test_evaluation_is_deterministic_and_resets_the_state(core):
    p, agent = _agent(core)
    policy, cores = agent.policy, [agent.actor_core, agent.critic_core]

    def evaluate(n):
        return p.task.evaluate(policy, primers=agent.primers(), episodes=n)

    assert evaluate(4) == evaluate(4)
    # Episode j starts from the same seed in any batch: the first 2 of 4 episodes are those of a batch of 2.
    assert evaluate(2)["returns"] == evaluate(4)["returns"][:2]
    # An untrained policy drops the pole early, so the rollout holds later episodes: at every episode start
    # ("is_init") the state entering the step is zero, and elsewhere it is not.
    env = make_task_env(p.task.name, 4, hide=p.task.hide, seed=0)
    for primer in agent.primers():
        env.append_transform(primer)
    from torchrl.envs import ExplorationType, set_exploration_type
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        first = env.rollout(episode_steps(p.task.name), policy, break_when_any_done=False)
    state_keys = [k for k in cores[0].in_keys if k not in ("observation", "is_init")]
    is_init = first["is_init"].squeeze(-1)
    assert is_init[:, 0].all() and is_init[:, 1:].any()
    for key in state_keys:
        state = first[key].flatten(2).abs().amax(-1)
        assert (state[is_init] == 0).all() and (state[~is_init] > 0).all()
    # The core itself resets where is_init is set: a non-zero state entering an episode start changes nothing.
    step = first[:, 0].select(*cores[0].in_keys)
    noisy = step.clone()
    for key in state_keys:
        noisy[key] = torch.randn_like(noisy[key])
    with torch.no_grad():
        torch.testing.assert_close(cores[0](step.clone())[cores[0].out_keys[0]],
                                   cores[0](noisy)[cores[0].out_keys[0]])


def test_gsde_noise_is_redrawn_every_k_steps_and_the_loss_scores_the_stored_action():
    _, agent = _agent("gru", "Pendulum-v1", ["--gsde", "3"])
    env = agent.collector.env  # with the agent's primers and the gSDE redraws
    from torchrl.envs import ExplorationType, set_exploration_type
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        trial = env.rollout(10, agent.policy)
    eps = trial["_eps_gSDE"]
    changed = [bool((eps[:, t] != eps[:, t - 1]).any()) for t in range(1, 10)]
    assert changed == [t % 3 == 0 for t in range(1, 10)]
    # the noisy action is the gSDE module's, and the loss actor's log-prob of it is the stored one
    assert not torch.allclose(trial["action"], trial["loc"])
    with torch.no_grad():
        dist = agent.loss_actor.get_dist(trial.clone())
    torch.testing.assert_close(dist.log_prob(trial["action"]), trial["action_log_prob"], rtol=0, atol=1e-5)


def test_the_task_tables_ctrnn_tau_and_set_over_it():
    # CartPole's CTRNN default is the per-unit spread its seeds 0-4 were measured with (docs/ppo_pomdp.md)
    import numpy as np

    measured = [float(f"{v:.3f}") for v in np.geomspace(1.5, 10, 64)]  # the list the runs were given by --set
    assert measured[0] == 1.5 and measured[-1] == 10.0 and len(set(measured)) == 64
    def ctrnn(*argv):
        return parse(argv).settings["ctrnn"]

    assert ctrnn("--env-id", "CartPole-v1")["tau"] == measured
    assert len(ctrnn("--env-id", "CartPole-v1", "--hidden", "16")["tau"]) == 16
    assert ctrnn("--env-id", "CartPole-v1", "--set", "tau=3")["tau"] == 3.0
    pendulum = ctrnn("--env-id", "Pendulum-v1")
    assert pendulum["tau"] == 2.0 and pendulum["centred"]  # Pendulum's CTRNN: one tau, its features centred
    assert pendulum["psi"] == 8.0 and ctrnn("--env-id", "CartPole-v1")["psi"] == 4.0  # Pendulum's psi 8
    assert ctrnn("--env-id", "Pendulum-v1", "--set", "psi=4")["psi"] == 4.0
    assert not ctrnn("--env-id", "CartPole-v1")["centred"]
    assert not ctrnn("--env-id", "Pendulum-v1", "--set", "centred=False")["centred"]


def test_the_long_cues_ctrnn_has_slow_units_and_psi_8_unless_the_flags_say_otherwise():
    import numpy as np

    # cue50's CTRNN (docs/suite.md): one tau a unit, 1.5 to 50 log-evenly, as --set 'tau_spread=[1.5,50]' gives
    cue = parse(["--env", "cue50", "--hidden", "79"]).settings["ctrnn"]
    given = parse(["--env", "cue50", "--hidden", "79", "--set", "tau_spread=[1.5,50]", "psi=8"]).settings["ctrnn"]
    assert cue == given and cue["psi"] == 8.0 and len(cue["tau"]) == 79
    assert np.allclose(cue["tau"], np.geomspace(1.5, 50, 79), rtol=1e-3)
    assert parse(["--env", "cue10"]).settings["ctrnn"]["tau"] == 2.0  # the short cue keeps the defaults
    plain = parse(["--env", "cue50", "--set", "tau=2", "psi=4"]).settings["ctrnn"]
    assert (plain["tau"], plain["psi"]) == (2.0, 4.0)


def test_mountaincars_ctrnn_has_its_own_units_and_centred_features_unless_the_flags_say_otherwise():
    # MountainCar's CTRNN: 46 units (the LSTM's parameters at 32) and centred features (docs/ppo_pomdp.md)
    p = parse(["--env-id", "MountainCarContinuous-v0", "--core", "ctrnn", "lstm"])
    assert (p.config.hidden, p.units["ctrnn"], p.units["lstm"], p.settings["ctrnn"]["centred"]) == (32, 46, 32, True)
    given = parse(["--env-id", "MountainCarContinuous-v0", "--hidden", "16", "--set", "centred=False"])
    assert (given.units["ctrnn"], given.settings["ctrnn"]["centred"]) == (16, False)
    agents = {kind: ppo.PPOAgent(p.config, p.task, kind, p.settings[kind], p.units[kind], 0, torch.device("cpu"))
              for kind in ("ctrnn", "lstm")}
    cores = {kind: [a.actor_core, a.critic_core] for kind, a in agents.items()}
    assert cores["ctrnn"][0].cell.output_size == 46 and cores["ctrnn"][0].centred
    assert cores["lstm"][0].lstm.hidden_size == 32
    # equal parameters within 3%: the CTRNN's two cores against the LSTM's
    n = {kind: core_parameters(c) for kind, c in cores.items()}
    assert abs(n["ctrnn"] - n["lstm"]) / n["lstm"] < 0.03, n


@pytest.mark.parametrize("env_id, extra, layer", [
    ("Pendulum-v1", [], torch.nn.ReLU),  # rl-zoo's activation_fn=nn.ReLU
    ("MountainCarContinuous-v0", [], torch.nn.Tanh),  # rl-zoo sets none: sb3's default
    ("MountainCarContinuous-v0", ["--activation", "relu"], torch.nn.ReLU),
])
def test_the_heads_activation_is_the_tasks_or_the_flags(env_id, extra, layer):
    p, agent = _agent("gru", env_id, extra)
    heads = [agent.policy, agent.critic]
    kinds = {type(m) for h in heads for m in h.modules() if isinstance(m, (torch.nn.ReLU, torch.nn.Tanh))}
    assert kinds == {layer} and p.config.activation == layer.__name__.lower()


def test_cli_errors_exit_2_before_any_folder(tmp_path, capsys):
    out = tmp_path / "run"
    cases = [
        (["--core", "rnn"], "--core"),
        (["--core", "gru", "gru"], "--core"),
        (["--set", "tau=0.5"], "tau"),
        (["--set", "tau=[2,3]"], "one per unit"),
        (["--set", "depth=3"], "no setting of the core(s) ctrnn"),
        (["--set", "learn_tau=yes"], "learn_tau"), (["--set", "centred=1"], "centred"),
        (["--set", "learn_tau=True", "tau=1"], "tau > 1"),
        (["--seq-len", "100"], "--seq-len"),
        (["--batch-size", "100"], "--batch-size"),
        (["--hide", "99"], "--hide: hide index 99 is out of range"),
        (["--hide", "0,1,2"], "every entry"),
        (["--frames", "100"], "--frames"),
        (["--env-id", "NoSuchEnv-v0"], "--env-id"),
        (["--env-id", "no_such_module:Thing-v0"], "no_such_module"),
        (["--env", "swingup", "--hide", "0"], "--hide"),
        (["--gamma", "1.5"], "--gamma"),
        (["--norm-freeze", "0"], "--norm-freeze"), (["--norm-freeze", "1.5"], "--norm-freeze"),
        (["--seeds", "2-1"], "--seeds"),
    ]
    for argv, needle in cases:
        with pytest.raises(SystemExit) as exc:
            ppo.main(argv + ["--out", str(out)])
        assert exc.value.code == 2, argv
        assert needle in capsys.readouterr().err, argv
        assert not out.exists()


def test_norm_freeze_stops_the_observation_statistics_after_its_fraction(tmp_path):
    """Pendulum's default (0.5): the first of two batches updates VecNorm's statistics, the second does not;
    with --norm-freeze 1 (the other tasks' default, sb3's VecNormalize) they update to the end."""
    norms = []
    for extra in ([], ["--norm-freeze", "1"]):
        p = plan(ppo.PPOAgent, ["--seeds", "0", "--out", str(tmp_path / str(len(extra)))] + TINY + extra)
        for run in p.runs():
            run.execute()
            norms.append(run.agent.obs_norm)
    frozen, updating = (json.loads((tmp_path / n / "ctrnn" / "seed0" / "metrics.json").read_text()) for n in ("0", "2"))
    assert frozen["norm_frozen_at_frames"] == 200 and frozen["settings"]["norm_freeze"] == 0.5
    assert updating["norm_frozen_at_frames"] is None and updating["settings"]["norm_freeze"] == 1.0
    counts = [int(norm._count["observation"]) for norm in norms]
    # the frozen run counted the first batch's 200 steps (and its resets' observations), the other both batches'
    assert norms[0].frozen and not norms[1].frozen
    assert 200 <= counts[0] < 250 and 400 <= counts[1] < 450
    assert parse(["--env-id", "CartPole-v1"]).config.norm_freeze == 1.0


def test_module_env_id(tmp_path, monkeypatch):
    """A ``module:EnvId`` id: the module registers the task when imported."""
    (tmp_path / "my_tasks.py").write_text(
        "import gymnasium\n"
        "from gymnasium.envs.classic_control import CartPoleEnv\n"
        "gymnasium.register('MyCartPole-v0', entry_point=CartPoleEnv, max_episode_steps=50)\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    task = parse(["--env-id", "my_tasks:MyCartPole-v0", "--hide", "1,3"]).task
    assert task.name == "MyCartPole-v0" and task.hide == (1, 3)
    env = task.make_env(2, 0)
    assert env.observation_spec["observation"].shape == (2, 2)
    assert env.rollout(60, break_when_any_done=False)["next", "step_count"].max() <= 50


@pytest.mark.parametrize("core", ["ctrnn", "lstm"])
def test_collected_steps_carry_the_critics_state(core):
    """Every collected step holds the critic core's state as the critic reached it (as sb3-contrib keeps it):
    a chunk cut anywhere in an episode starts the critic from there, not from zero."""
    from torchrl.collectors import Collector

    _, agent = _agent(core)
    env = agent.collector.env
    critic_core = agent.critic_core
    batch = next(iter(Collector(env, agent.collect, frames_per_batch=2 * 40, total_frames=2 * 40)))
    batch = batch.reshape(env.batch_size[0], -1)
    keys = [k for k in critic_core.in_keys if k not in ("observation", "is_init")]
    is_init = batch["is_init"].squeeze(-1)
    assert (~is_init).any()
    for key in keys:
        state = batch[key].flatten(2).abs().amax(-1)
        assert (state[~is_init] > 0).all()
        # what enters step t + 1 is what the critic left at step t
        torch.testing.assert_close(batch[key][:, 1:], batch["next", key][:, :-1])
    # and the critic's features step by step are those of one recurrent-mode pass over the whole sequence
    from torchrl.modules import set_recurrent_mode
    with torch.no_grad(), set_recurrent_mode(True):
        run = critic_core(batch.select(*critic_core.in_keys).clone())
    out_key = critic_core.out_keys[0]
    torch.testing.assert_close(run[out_key], batch[out_key], atol=1e-5, rtol=1e-4)


def test_the_set_help_names_every_ctrnn_setting():
    from ctrnn_torchrl.modules.cores import CTRNN_DEFAULTS, SET_HELP

    assert all(f"{name}=" in SET_HELP for name in CTRNN_DEFAULTS)
