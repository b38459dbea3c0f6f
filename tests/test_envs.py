"""Tests of the swing-up pendulum (Sec. 3, Eq. 14) and its observation transforms."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import GymEnv, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from ctrnn_torchrl.envs import (
    AngleOnlyObservation,
    HideObservation,
    SwingUpPendulumEnv,
    make_swingup_env,
)

# Sec. 3 parameters, written out again so that the tests do not trust the env's.
M, L, G, GAMMA, U_MAX, DT = 0.5, 1.4, 9.8, 0.1, 2.0, 0.05
INERTIA = M * L**2 / 3
T = np.arange(120) * DT
# A resonant bang-bang sequence swings the pendulum to |theta| ~ 2.8 rad (near
# the top, far from linear) without over-rotating; float32 so the env sees it exactly.
TORQUES = (1.9 * np.sign(np.sin(3.0 * T + 0.3)) + 0.1 * np.cos(7.0 * T)).astype(np.float32)


def reference(torques, substeps=250, theta=0.0, omega=0.0):
    """Eq. 14 by the RK4 3/8 rule (a different tableau than the env's) at 2e-4 s, float64."""

    def acc(th, om, u):
        return (-0.5 * M * G * L * math.sin(th) - GAMMA * om + u) / INERTIA

    h = DT / substeps
    out = []
    for u in np.clip(np.asarray(torques, np.float64), -U_MAX, U_MAX):
        for _ in range(substeps):
            k1t, k1o = omega, acc(theta, omega, u)
            k2t = omega + h * k1o / 3
            k2o = acc(theta + h * k1t / 3, k2t, u)
            k3t = omega + h * (k2o - k1o / 3)
            k3o = acc(theta + h * (k2t - k1t / 3), k3t, u)
            k4t = omega + h * (k1o - k2o + k3o)
            k4o = acc(theta + h * (k1t - k2t + k3t), k4t, u)
            theta += h * (k1t + 3 * (k2t + k3t) + k4t) / 8
            omega += h * (k1o + 3 * (k2o + k3o) + k4o) / 8
        out.append((theta, omega))
    return np.array(out)


def run(env, torques):
    """Steps ``env`` from a reset through ``torques`` ([steps, *batch]); stacks the outputs."""
    td = env.reset()
    outs = []
    for u in torques:
        td["action"] = torch.as_tensor(np.asarray(u, np.float32)).reshape(env.action_spec.shape)
        td = env.step(td)
        outs.append(td["next"].select("theta", "theta_dot", "reward", "terminated").clone())
        td = td["next"]
    return torch.stack(outs)


@pytest.fixture(scope="module")
def ref_traj():
    return reference(TORQUES)


def test_reference_is_converged(ref_traj):
    half = reference(TORQUES[:40], substeps=125)
    assert np.abs(half - ref_traj[:40]).max() < 1e-10
    assert np.abs(ref_traj[:, 0]).max() > 2.5  # the test covers the nonlinear range


@pytest.mark.usefixtures("paths")  # and on the torch paths
@pytest.mark.parametrize("batch_size", [None, 2])  # Python-float and NumPy paths
def test_trajectory_matches_exact_ode(ref_traj, batch_size):
    env = SwingUpPendulumEnv(batch_size=batch_size, dtype=torch.float64)
    torques = TORQUES if batch_size is None else np.stack([TORQUES, -TORQUES], -1)
    out = run(env, torques)
    theta = out["theta"].reshape(120, -1).numpy()
    theta_dot = out["theta_dot"].reshape(120, -1).numpy()
    sign = np.array([1.0, -1.0])[: theta.shape[1]]  # Eq. 14 is odd in (theta, U)
    assert np.abs(theta - sign * ref_traj[:, :1]).max() <= 1e-6
    assert np.abs(theta_dot - sign * ref_traj[:, 1:]).max() <= 1e-5
    r = ((1 - np.cos(ref_traj[:, 0])) / 2) ** 2
    np.testing.assert_allclose(out["reward"].reshape(120, -1)[:, 0].numpy(), r, atol=1e-6)
    assert not out["terminated"].any()


def test_default_outputs_are_float32():
    out = run(SwingUpPendulumEnv(), TORQUES[:3])
    assert out["theta"].dtype == out["theta_dot"].dtype == out["reward"].dtype == torch.float32
    assert out["theta"].shape == (3, 1)


def test_small_angle_damped_period():
    # Linearised Eq. 14: I theta'' + gamma theta' + (m g l / 2) theta = 0.
    w0 = math.sqrt(0.5 * M * G * L / INERTIA)
    zeta = GAMMA / (2 * math.sqrt(0.5 * M * G * L * INERTIA))
    wd = w0 * math.sqrt(1 - zeta**2)
    torques = np.zeros(120, np.float32)
    torques[0] = 0.01  # a small kick, then free motion
    theta = run(SwingUpPendulumEnv(dtype=torch.float64), torques)["theta"][:, 0].numpy()
    assert np.abs(theta).max() < 1e-2
    i = np.nonzero(np.sign(theta[1:-1]) != np.sign(theta[2:]))[0] + 1
    crossings = DT * (i + 1 + theta[i] / (theta[i] - theta[i + 1]))  # t of sample k is (k + 1) DT
    assert len(crossings) >= 5
    half_periods = np.diff(crossings)
    np.testing.assert_allclose(half_periods, math.pi / wd, rtol=2e-3)
    # Friction: each half period shrinks the swing by exp(-zeta w0 pi / wd).
    peaks = [np.abs(theta[a:b]).max() for a, b in zip(i[:-1], i[1:])]
    np.testing.assert_allclose(
        np.array(peaks[1:]) / peaks[:-1], math.exp(-zeta * w0 * math.pi / wd), rtol=2e-2
    )


def energy_pump(td):
    """Bang-bang energy pumping, U = 2 sign(theta_dot): over-rotates after ~56 steps."""
    td["action"] = torch.where(td["truth", "theta_dot"] >= 0, 2.0, -2.0)
    return td


# A 10 ms control period moves theta by < 0.1 rad a step: the limit is checked to ~1.5%.
@pytest.mark.parametrize("control_period", [DT, 0.01])
def test_over_rotation_terminates_with_minus_one(control_period):
    steps = round(6 / control_period)
    env = make_swingup_env(control_period=control_period, max_steps=steps)
    rollout = env.rollout(steps, energy_pump)
    nxt = rollout["next"]
    assert rollout.shape[0] < steps
    assert nxt["terminated"][-1].item() and nxt["done"][-1].item()
    assert nxt["reward"][-1].item() == -1.0
    assert abs(nxt["truth", "theta"][-1].item()) > 2 * math.pi
    assert not nxt["terminated"][:-1].any()
    assert (np.abs(nxt["truth", "theta"][:-1].numpy()) <= 2 * math.pi).all()
    assert ((nxt["reward"][:-1] >= 0) & (nxt["reward"][:-1] <= 1)).all()
    # theta is unwrapped: it runs through pi without a 2 pi jump.
    assert np.abs(np.diff(nxt["truth", "theta"][:, 0].numpy())).max() < 1.0


def test_torque_is_clipped():
    env = SwingUpPendulumEnv(dtype=torch.float64)
    u = np.where(TORQUES[:30] > 0, 5.0, -7.0)
    clipped = run(env, np.where(TORQUES[:30] > 0, 2.0, -2.0))
    assert torch.equal(run(env, u)["theta"], clipped["theta"])


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_action_raises(bad):
    env = SwingUpPendulumEnv(batch_size=3)
    td = env.reset()
    td["action"] = torch.tensor([[0.0], [bad], [1.0]])
    with pytest.raises(ValueError, match=r"'action'.*batch index \(1,\)"):
        env.step(td)


@pytest.mark.parametrize("shape", [(3,), (3, 2), (3, 1, 1)])
def test_wrong_action_shape_raises(shape):
    env = SwingUpPendulumEnv(batch_size=3)
    td = env.reset()
    td["action"] = torch.zeros(shape)
    with pytest.raises(ValueError, match=r"'action' must have shape .*\(3, 1\)"):
        env.step(td)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"length": 0.0},
        {"mass": -0.5},
        {"control_period": 0.0},
        {"substeps": 0},
        {"substeps": 2.5},
        {"integrator": "rk45"},
        {"friction": -0.1},
        {"max_torque": 0.0},
        {"gravity": float("nan")},
        {"inertia": 0.0},
        {"batch_size": (0,)},
    ],
)
def test_bad_parameters_raise(kwargs):
    name = next(iter(kwargs))
    with pytest.raises(ValueError, match=name):
        SwingUpPendulumEnv(**kwargs)


def test_batch_equals_separate_runs_with_partial_reset():
    torques = np.stack([TORQUES, -0.5 * TORQUES, np.roll(TORQUES, 7)], -1)[:60]
    env = SwingUpPendulumEnv(batch_size=3)
    td = env.reset()
    batched = []
    for k, u in enumerate(torques):
        if k == 30:  # reset pendulum 1 only
            td["_reset"] = torch.tensor([[False], [True], [False]])
            td = env.reset(td)
            assert td["theta"][1].item() == td["theta_dot"][1].item() == 0.0
        td["action"] = torch.from_numpy(u).reshape(3, 1)
        td = env.step(td)
        batched.append(td["next"].select("theta", "theta_dot", "reward").clone())
        td = td["next"]
    batched = torch.stack(batched, 1)
    single = SwingUpPendulumEnv()
    for i in range(3):
        if i == 1:  # two separate trials around the reset
            expected = torch.cat([run(single, torques[:30, i]), run(single, torques[30:, i])])
        else:
            expected = run(single, torques[:, i])
        for key in ("theta", "theta_dot", "reward"):
            assert torch.equal(batched[i][key], expected[key]), (i, key)


def test_rollout_resets_only_done_pendulums():
    env = make_swingup_env(2)

    def policy(td):  # pendulum 0 pumps and over-rotates; pendulum 1 holds 1 N m
        energy_pump(td)
        td["action"][1] = 1.0
        return td

    rollout = env.rollout(120, policy, break_when_any_done=False)
    end = rollout["next", "terminated"][0, :, 0].nonzero()[0].item()
    assert rollout["is_init"][0, end + 1].item()
    assert rollout["truth", "theta"][0, end + 1].item() == 0
    assert not rollout["is_init"][1, 1:].any()
    steady = run(SwingUpPendulumEnv(), np.ones(120, np.float32))
    assert torch.equal(rollout["next", "truth", "theta"][1], steady["theta"])


def test_observation_hides_velocity_and_keeps_truth():
    env = make_swingup_env()
    spec = env.observation_spec
    assert "theta" not in spec.keys() and "theta_dot" not in spec.keys()
    assert spec["observation"].shape == (1,) and spec["observation"].dtype == torch.float32
    assert set(spec["truth"].keys()) == {"theta", "theta_dot"}
    rollout = env.rollout(120, energy_pump)
    assert "theta_dot" not in rollout.keys() and "theta_dot" not in rollout["next"].keys()
    theta = rollout["next", "truth", "theta"]
    obs = rollout["next", "observation"]
    np.testing.assert_allclose(obs[:-1], (theta[:-1] + 2 * math.pi) / (4 * math.pi), atol=1e-6)
    assert obs.min() >= 0 and obs.max() <= 1  # clipped at the over-rotation step
    assert rollout["observation"][0].item() == 0.5  # theta = 0 at the start


def test_observation_mappings():
    full = make_swingup_env(full_observation=True)
    assert full.observation_spec["observation"].shape == (2,)
    rollout = full.rollout(40, energy_pump)
    obs, truth = rollout["next", "observation"], rollout["next", "truth"]
    np.testing.assert_allclose(obs[:, 1:], 0.5 + truth["theta_dot"] / (8 * math.pi), atol=1e-6)
    wrapped = make_swingup_env(mapping="wrapped").rollout(120, energy_pump)
    theta = wrapped["next", "truth", "theta"].double()
    expected = torch.remainder(theta, 2 * math.pi) / (2 * math.pi)
    np.testing.assert_allclose(wrapped["next", "observation"], expected, atol=1e-6)
    with pytest.raises(ValueError, match="mapping"):
        AngleOnlyObservation("sqrt")


def test_radians_give_the_angle_and_speed_in_physical_units():
    env = make_swingup_env(3, full_observation=True, radians=True)
    check_env_specs(env)
    rollout = env.rollout(40, energy_pump)
    obs, truth = rollout["next", "observation"], rollout["next", "truth"]
    np.testing.assert_allclose(obs[..., 0], truth["theta"][..., 0], atol=1e-5)
    np.testing.assert_allclose(obs[..., 1], truth["theta_dot"][..., 0], atol=1e-4)
    assert rollout["observation"][:, 0].abs().max() == 0  # at rest, centred
    wrapped = make_swingup_env(None, mapping="wrapped", radians=True).rollout(5, energy_pump)
    assert wrapped["observation"][0].item() == pytest.approx(-math.pi)  # theta = 0 is the wrapped range's start
    with pytest.raises(ValueError, match="radians"):
        make_swingup_env(radians=True, mapping=lambda theta: theta / 10)


@pytest.mark.parametrize("batch_size", [None, 4, (2, 3)])
@pytest.mark.parametrize("full_observation", [False, True])
def test_check_env_specs(batch_size, full_observation):
    env = make_swingup_env(batch_size, full_observation=full_observation)
    check_env_specs(env)
    expected = {None: (), 4: (4,), (2, 3): (2, 3)}[batch_size]
    assert env.batch_size == expected


@pytest.mark.parametrize("cls", [SerialEnv, ParallelEnv])
def test_batched_envs(cls):
    kwargs = {"mp_start_method": "fork"} if cls is ParallelEnv else {}
    env = cls(2, make_swingup_env, **kwargs)
    try:
        check_env_specs(env)
        rollout = env.rollout(5)
        assert rollout["next", "observation"].shape == (2, 5, 1)
    finally:
        env.close()


def test_euler_option_is_the_papers_first_order_scheme():
    euler = SwingUpPendulumEnv(integrator="euler", dtype=torch.float64)
    assert euler.substeps == 1000 and euler.control_period / euler.substeps == pytest.approx(5e-5)
    ref = reference(TORQUES[:40])[:, 0]
    err = np.abs(run(euler, TORQUES[:40])["theta"][:, 0].numpy() - ref).max()
    rk4 = run(SwingUpPendulumEnv(dtype=torch.float64), TORQUES[:40])["theta"][:, 0].numpy()
    assert np.abs(rk4 - ref).max() * 100 < err < 1e-1  # close, but far less exact than RK4
    coarse = SwingUpPendulumEnv(integrator="euler", substeps=500, dtype=torch.float64)
    err_coarse = np.abs(run(coarse, TORQUES[:40])["theta"][:, 0].numpy() - ref).max()
    assert 1.8 < err_coarse / err < 2.2  # explicit Euler converges at first order


def test_set_seed_keeps_contract_and_determinism():
    env = make_swingup_env()
    assert isinstance(env.set_seed(0), int)
    first = env.rollout(20, energy_pump)
    env.set_seed(1)
    again = env.rollout(20, energy_pump)
    assert torch.equal(again["next", "truth", "theta"], first["next", "truth", "theta"])


def test_hide_observation_on_gym_pendulum():
    env = TransformedEnv(GymEnv("Pendulum-v1"), HideObservation([2]))
    check_env_specs(env, seed=0)
    spec = env.observation_spec["observation"]
    assert spec.shape == (2,)
    assert torch.equal(spec.space.low, torch.tensor([-1.0, -1.0]))
    assert torch.equal(spec.space.high, torch.tensor([1.0, 1.0]))
    full = GymEnv("Pendulum-v1")
    env.set_seed(3)
    full.set_seed(3)
    zero = TensorDict(action=torch.zeros(1))

    def policy(td):
        return td.update(zero)

    hidden = env.rollout(5, policy)["next", "observation"]
    assert torch.equal(hidden, full.rollout(5, policy)["next", "observation"][:, :2])
    negative = TransformedEnv(GymEnv("Pendulum-v1"), HideObservation([-1]))
    assert negative.observation_spec["observation"] == spec


def test_a_gym_box_action_is_clipped_into_the_task_and_kept_as_written():
    # MountainCarContinuous-v0 pushes with clip(a, -1, 1) but charges 0.1 a^2 for the a it is given:
    # unclipped, a Gaussian policy's a = 3 cost 0.9 a step for the force of 1 (sb3 clips before the task).
    from ctrnn_torchrl.envs import make_gym_env

    rewards, observations = {}, {}
    for a in (1.0, 3.0, -5.0, -1.0):
        env = make_gym_env("MountainCarContinuous-v0", 2, hide=[1], seeds=0)
        push = torch.full((2, 1), a)
        policy = TensorDictModule(lambda obs: push.clone(), in_keys=["observation"], out_keys=["action"])
        rollout = env.rollout(4, policy)
        assert torch.equal(rollout["action"], torch.full((2, 4, 1), a))  # the policy's action, kept for the loss
        rewards[a], observations[a] = rollout["next", "reward"], rollout["next", "observation"]
    assert torch.equal(rewards[3.0], rewards[1.0]) and torch.equal(observations[3.0], observations[1.0])
    assert torch.equal(rewards[-5.0], rewards[-1.0]) and torch.equal(observations[-5.0], observations[-1.0])
    torch.testing.assert_close(rewards[1.0], torch.full((2, 4, 1), -0.1))
    assert make_gym_env("Pendulum-v1", 1).action_spec == GymEnv("Pendulum-v1").action_spec.expand(1, 1)


@pytest.mark.parametrize(
    ("indices", "error", "match"),
    [
        ([3], IndexError, r"index 3 .*'observation' of size 3"),
        ([-4], IndexError, r"index -4 .*'observation' of size 3"),
        ([0, 1, 2], ValueError, "every entry"),
    ],
)
def test_hide_observation_bad_index(indices, error, match):
    env = TransformedEnv(GymEnv("Pendulum-v1"), HideObservation(indices))
    with pytest.raises(error, match=match):
        env.observation_spec


def test_a_step_without_an_action_names_the_key():
    env = SwingUpPendulumEnv(batch_size=2)
    td = env.reset()
    with pytest.raises(KeyError, match="'action'"):
        env.step(td)


def test_discounted_return_scaling_follows_the_running_return_by_hand():
    from tensordict import TensorDict

    from ctrnn_torchrl.envs.pomdp import DiscountedReturnScaling

    gamma, scale = 0.9, DiscountedReturnScaling(0.9)
    rewards = [[1.0, -2.0], [0.5, 3.0], [2.0, 1.0], [1.0, 1.0]]
    dones = [[False, False], [True, False], [False, False], [False, True]]
    count, mean, var, ret = 1e-4, 0.0, 1.0, [0.0, 0.0]
    for r, d in zip(rewards, dones):
        ret = [gamma * g + x for g, x in zip(ret, r)]
        b_mean = sum(ret) / 2
        b_var = sum((g - b_mean) ** 2 for g in ret) / 2
        total = count + 2
        delta = b_mean - mean
        var = (var * count + b_var * 2 + delta**2 * count * 2 / total) / total
        mean, count = mean + delta * 2 / total, total
        expected = [max(-10.0, min(10.0, x / (var + 1e-8) ** 0.5)) for x in r]
        nxt = TensorDict({"reward": torch.tensor(r).unsqueeze(-1), "done": torch.tensor(d).unsqueeze(-1)}, [2])
        out = scale._step(TensorDict({}, [2]), nxt)
        torch.testing.assert_close(out["reward"].squeeze(-1), torch.tensor(expected), rtol=1e-6, atol=1e-6)
        ret = [0.0 if done else g for g, done in zip(ret, d)]
    assert scale.count.item() == pytest.approx(count) and scale.var.item() == pytest.approx(var)
    frozen = scale.freeze()
    before = frozen.var.clone()
    frozen._step(TensorDict({}, [2]), TensorDict({"reward": torch.ones(2, 1), "done": torch.zeros(2, 1, dtype=torch.bool)}, [2]))
    assert torch.equal(frozen.var, before)


@pytest.mark.parametrize("task, hide", [("swingup", []), ("Pendulum-v1", [2])])
def test_the_last_action_is_appended_to_the_observation_and_zero_after_a_reset(task, hide):
    from ctrnn_torchrl.envs.pomdp import episode_steps, make_task_env
    from ctrnn_torchrl.envs.transforms import LastAction

    if LastAction is None:
        with pytest.raises(ImportError, match=r"torchrl >= 0.15.*LastAction"):
            make_task_env(task, 2, hide=hide, seed=0, last_action=True)
        return
    plain = make_task_env(task, 2, hide=hide, seed=0)
    env = make_task_env(task, 2, hide=hide, seed=0, last_action=True)
    check_env_specs(env)
    n = plain.observation_spec["observation"].shape[-1]
    assert env.observation_spec["observation"].shape[-1] == n + 1
    steps = episode_steps(task)
    roll = env.rollout(steps + 3, break_when_any_done=False)
    obs, nxt, act = roll["observation"], roll["next", "observation"], roll["action"]
    assert (nxt[..., n:] == act).all()  # the action just taken, beside the task's own entries
    init = roll["is_init"].squeeze(-1)
    assert init[:, 0].all() and init[:, steps].all()  # the start and the reset after the time limit
    assert (obs[init][..., n:] == 0).all() and (obs[~init][..., n:] != 0).all()
    torch.manual_seed(0)
    again = plain.rollout(5)  # the task's own entries unchanged by the transforms
    plain_obs = again["observation"]
    torch.manual_seed(0)
    assert torch.equal(make_task_env(task, 2, hide=hide, seed=0, last_action=True).rollout(5)["observation"][..., :n],
                       plain_obs)
