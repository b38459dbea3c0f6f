"""The continuous TD error (Eq. 5), the value target (Eq. 12) and the actor-critic loss (Eqs. 12-13)."""
import math

import pytest
import torch
from tensordict import TensorDict

from ctrnn_torchrl.modules import CTRNNCell
from ctrnn_torchrl.objectives import ContinuousTDEstimator, CTRNNActorCriticLoss, continuous_td_error, lambda_advantage


def test_eq5_on_a_four_step_trajectory_by_hand():
    # tau = 4, dt = 1: k = 1/4, r_hat[t] = 3/4 V[t+1] + 1/4 r[t] - V[t], V[4] = 0.
    value = torch.tensor([0.2, 0.4, 0.6, 0.8])
    reward = torch.tensor([0.0, 0.4, 0.8, 1.0])
    expected = torch.tensor([
        0.75 * 0.4 + 0.25 * 0.0 - 0.2,  # 0.1
        0.75 * 0.6 + 0.25 * 0.4 - 0.4,  # 0.15
        0.75 * 0.8 + 0.25 * 0.8 - 0.6,  # 0.2
        0.75 * 0.0 + 0.25 * 1.0 - 0.8,  # -0.55
    ])
    got = continuous_td_error(value, reward, torch.ones(4, dtype=torch.bool), tau_value=4.0)
    torch.testing.assert_close(got, expected)


def test_padding_is_terminal_and_contributes_nothing():
    value = torch.tensor([0.2, 0.4, 0.9, 0.9])
    reward = torch.tensor([0.0, 0.4, 5.0, 5.0])
    mask = torch.tensor([True, True, False, False])
    got = continuous_td_error(value, reward, mask, tau_value=4.0)
    torch.testing.assert_close(got, torch.tensor([0.75 * 0.4 - 0.2, 0.25 * 0.4 - 0.4, 0.0, 0.0]))


def test_the_lambda_return_by_hand():
    # the trial of the test above: tau = 4 (discount 3/4, rewards scaled by 1/4), V[4] = 0, lambda = 1/2
    value = torch.tensor([0.2, 0.4, 0.6, 0.8])
    reward = torch.tensor([0.0, 0.4, 0.8, 1.0])
    ones = torch.ones(4, dtype=torch.bool)
    r_hat = continuous_td_error(value, reward, ones, tau_value=4.0)
    # G[t] = r[t]/4 + 3/4 ((1 - lambda) V[t+1] + lambda G[t+1]), G[3] = r[3]/4: the lambda-return, by hand
    g3 = 0.25 * 1.0
    g2 = 0.25 * 0.8 + 0.75 * (0.5 * 0.8 + 0.5 * g3)
    g1 = 0.25 * 0.4 + 0.75 * (0.5 * 0.6 + 0.5 * g2)
    g0 = 0.25 * 0.0 + 0.75 * (0.5 * 0.4 + 0.5 * g1)
    got = lambda_advantage(r_hat, ones, tau_value=4.0, lmbda=0.5)
    torch.testing.assert_close(got + value, torch.tensor([g0, g1, g2, g3]))
    # lambda = 0 is TD(0); lambda = 1 the discounted reward to come (Monte Carlo) less V
    torch.testing.assert_close(lambda_advantage(r_hat, ones, tau_value=4.0, lmbda=0.0), r_hat)
    to_come = torch.tensor([sum(0.25 * reward[s] * 0.75 ** (s - t) for s in range(t, 4)) for t in range(4)])
    torch.testing.assert_close(lambda_advantage(r_hat, ones, tau_value=4.0, lmbda=1.0) + value, to_come)
    # padding: a trial that ended after two steps, its end terminal, nothing past it
    mask = torch.tensor([True, True, False, False])
    short = lambda_advantage(continuous_td_error(value, reward, mask, tau_value=4.0), mask, tau_value=4.0, lmbda=0.5)
    torch.testing.assert_close(short, torch.tensor([0.75 * 0.4 - 0.2 + 0.375 * (0.25 * 0.4 - 0.4), 0.25 * 0.4 - 0.4, 0, 0]))


def test_the_loss_with_td_lambda_gates_and_targets_by_the_advantage():
    cell = CTRNNCell(1, 4, 1, 3, feedback=(1, 2))
    trials = _trials()
    loss = CTRNNActorCriticLoss(cell, phi=50.0, tau_value=4.0, td_lambda=0.5, recompute_targets=False)
    out = loss(trials)
    with torch.no_grad():
        values, _, _ = cell.scan(trials["observation"], trials["observation"].new_zeros(2, cell.state_size))
    stored = trials["state_value"].squeeze(-1)
    adv = lambda_advantage(continuous_td_error(stored, trials["next", "reward"].squeeze(-1), trials["mask"], tau_value=4.0),
                           trials["mask"], tau_value=4.0, lmbda=0.5)
    v = values[..., 1]
    torch.testing.assert_close(out["loss_value"], (0.5 * (v - stored - adv) ** 2).mean(), rtol=1e-5, atol=1e-7)
    u = (trials["action"].squeeze(-1) + 2) / 4
    gate = torch.sigmoid(50.0 * adv)
    torch.testing.assert_close(out["loss_action"], (0.5 * gate * (values[..., 2] - u) ** 2).mean(), rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match="td_lambda"):
        CTRNNActorCriticLoss(cell, td_lambda=1.5)


def test_estimator_writes_td_error_and_eq12_target():
    td = TensorDict(
        {"state_value": torch.tensor([[0.2], [0.4]]), ("next", "reward"): torch.tensor([[0.0], [1.0]])}, [2]
    )
    ContinuousTDEstimator(tau_value=2.0)(td)
    torch.testing.assert_close(td["td_error"].squeeze(-1), torch.tensor([0.5 * 0.4 - 0.2, 0.5 * 1.0 - 0.4]))
    # Eq. 12: V* = V + r_hat, i.e. (1 - k) V[t+1] + k r[t]
    torch.testing.assert_close(td["value_target"].squeeze(-1), torch.tensor([0.2, 0.5]))
    with pytest.raises(KeyError, match="state_value"):
        ContinuousTDEstimator()(TensorDict({("next", "reward"): torch.zeros(2, 1)}, [2]))


def test_td0_fixed_point_is_the_discounted_reward():
    # With a constant reward r the consistent value is r (Eq. 2 is normalised).
    T = 400
    reward = torch.full((T,), 0.7)
    value = torch.full((T,), 0.7)
    r_hat = continuous_td_error(value, reward, torch.ones(T, dtype=torch.bool), tau_value=10.0)
    assert r_hat[:-1].abs().max() < 1e-6


def _trials(B=2, T=6, obs=1):
    g = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            "observation": torch.rand(B, T, obs, generator=g),
            ("next", "observation"): torch.rand(B, T, obs, generator=g),
            "action": torch.rand(B, T, 1, generator=g) * 4 - 2,
            ("next", "reward"): torch.rand(B, T, 1, generator=g),
            "state_value": torch.rand(B, T, 1, generator=g),
            "mask": torch.ones(B, T, dtype=torch.bool),
        },
        [B, T],
    )


@pytest.mark.usefixtures("paths")  # and on the torch paths
def test_eq13_weights_and_action_loss_by_hand():
    torch.manual_seed(0)
    cell = CTRNNCell(1, 4, 2, 3, feedback=(1, 2))
    trials = _trials()
    phi = 20.0
    loss = CTRNNActorCriticLoss(cell, phi=phi, tau_value=5.0, recompute_targets=False)
    out = loss(trials)
    # Recompute by hand from the network's outputs.
    with torch.no_grad():
        o, _, _ = cell.scan(trials["observation"], torch.zeros(2, cell.state_size))
        v_stored = trials["state_value"].squeeze(-1)
        r = trials["next", "reward"].squeeze(-1)
        nxt = torch.cat([v_stored[:, 1:], torch.zeros(2, 1)], -1)
        r_hat = 0.8 * nxt + 0.2 * r - v_stored
        w = 1 / (1 + torch.exp(-phi * r_hat))  # Eq. 13's sigma(phi r_hat)
        u_real = (trials["action"].squeeze(-1) + 2) / 4
        expected_action = (0.5 * w * (o[..., 2] - u_real) ** 2).mean()
        expected_value = (0.5 * (o[..., 1] - (v_stored + r_hat)) ** 2).mean()
        expected_pred = (0.5 * (o[..., 0] - trials["next", "observation"].squeeze(-1)) ** 2).mean()
    torch.testing.assert_close(out["loss_action"].detach(), expected_action)
    torch.testing.assert_close(out["loss_value"].detach(), expected_value)
    torch.testing.assert_close(out["loss_prediction"].detach(), expected_pred)
    assert 0 < float(w.min()) and float(w.max()) < 1


def test_backward_reaches_every_parameter():
    cell = CTRNNCell(1, 10, 3, 3, feedback=(1, 2), learn_tau=True)
    out = CTRNNActorCriticLoss(cell)(_trials())
    (out["loss_prediction"] + out["loss_value"] + out["loss_action"]).backward()
    for name, p in cell.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_a_failed_short_trial_contributes_nothing_past_its_end():
    torch.manual_seed(1)
    cell = CTRNNCell(1, 6, 2, 3, feedback=(1, 2))
    loss = CTRNNActorCriticLoss(cell)
    trials = _trials(B=1, T=8)
    trials["mask"][:, 5:] = False
    base = loss(trials)
    changed = trials.clone()
    for key in ("observation", ("next", "observation"), "action", ("next", "reward"), "state_value"):
        changed[key][:, 5:] = 123.0
    again = loss(changed)
    for key in ("loss_prediction", "loss_value", "loss_action"):
        torch.testing.assert_close(again[key], base[key])
    (again["loss_value"] + again["loss_action"]).backward()
    assert all(torch.isfinite(p.grad).all() for p in cell.parameters())


@pytest.mark.usefixtures("paths")  # and on the torch paths
def test_ensemble_loss_equals_the_sum_of_single_losses():
    cells = []
    for s in range(3):
        torch.manual_seed(s)
        cells.append(CTRNNCell(1, 5, 2, 3, feedback=(1, 2)))
    params = TensorDict.from_modules(*cells, as_module=True)
    base = CTRNNCell(1, 5, 2, 3, feedback=(1, 2))
    phis = torch.tensor([10.0, 30.0, 60.0])
    trials = torch.stack([_trials() for _ in range(3)], 0)
    ens = CTRNNActorCriticLoss(base, ensemble_params=params, phi=phis)(trials)
    for key in ("loss_prediction", "loss_value", "loss_action"):
        singles = sum(CTRNNActorCriticLoss(c, phi=float(p))(trials[k])[key] for k, (c, p) in enumerate(zip(cells, phis)))
        torch.testing.assert_close(ens[key], singles)


def test_bad_arguments_raise():
    cell = CTRNNCell(1, 4, 2, 3)
    with pytest.raises(ValueError, match="value_index"):
        CTRNNActorCriticLoss(cell, value_index=5)
    with pytest.raises(ValueError, match="tau_value"):
        CTRNNActorCriticLoss(cell, tau_value=0.0)
    with pytest.raises(TypeError, match="CTRNNCell"):
        CTRNNActorCriticLoss(torch.nn.Linear(2, 2))
    loss = CTRNNActorCriticLoss(cell)
    with pytest.raises(KeyError, match="action"):
        loss(_trials().exclude("action"))
    with pytest.raises(ValueError, match=r"\[B, T\]"):
        loss(_trials()[0])
    assert math.isfinite(float(loss(_trials())["loss_value"].detach()))
