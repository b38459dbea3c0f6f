"""The native rollout equals TorchRL's env.rollout of the same policy (same keys, values to 1e-6 relative)."""
import pytest
import torch

from ctrnn_torchrl import _native
from ctrnn_torchrl.envs import make_swingup_env
from ctrnn_torchrl.learners import BatchedLearners, LearnerConfig
from ctrnn_torchrl.envs.native import native_rollout, rollout_layout, swingup_kernel_env

pytestmark = pytest.mark.skipif(not _native.available(), reason="the native kernels are not built")

KEYS = {"observation": "observation", "state": "recurrent_state_ctrnn", "output": "ctrnn_output",
        "context": "ctrnn_context", "prediction": "predicted_observation", "value": "state_value", "action": "action"}


def _compare(learners, steps, env=None, tol=1e-6):
    """Both rollouts; floats equal to ``tol`` (absolute and relative). The network's float32 sums are ordered
    differently by MKL and by the kernel; a pendulum driven hard (over-rotations) amplifies such a last-bit
    difference over a trial to ~1e-5."""
    env = env or learners.env
    spec = swingup_kernel_env(env)
    assert spec is not None
    with learners.params.to_module(learners.module.cell):
        ref = env.rollout(steps, learners.policy, break_when_any_done=False)
        fast = native_rollout(spec, learners.module.cell, steps, learners.noise.noise, action_low=-2.0,
                              action_high=2.0, keys=KEYS, **rollout_layout(learners.module, learners.policy[1])[1])
    assert set(ref.keys(True, True)) == set(fast.keys(True, True))
    for key in ref.keys(True, True):
        a, b = ref.get(key), fast.get(key)
        assert a.shape == b.shape and a.dtype == b.dtype, key
        if a.dtype == torch.bool or not a.is_floating_point():
            assert torch.equal(a, b), key
        else:
            torch.testing.assert_close(b, a, atol=tol, rtol=tol, msg=str(key))
    return ref


@pytest.mark.parametrize("seeds, k", [([0], 1), ([0, 1, 2], 1), ([0, 1], 5)])
@pytest.mark.parametrize("full", [False, True])
def test_native_rollout_is_env_rollout(seeds, k, full):
    learners = BatchedLearners(seeds, LearnerConfig(trials_per_update=k, full_observation=full))
    with torch.no_grad():  # a livelier policy than the initial one
        for key, value in learners.params.items(True, True):
            if value.requires_grad:
                value.mul_(3.0)
    learners.noise.resample(torch.full((len(seeds),), 0.8), learners.generators)
    _compare(learners, 120)


def test_native_rollout_resets_after_an_over_rotation_and_a_time_out_as_env_rollout_does():
    learners = BatchedLearners([0, 1], LearnerConfig(trials_per_update=16, noise_correlation=10.0))
    learners.noise.resample(torch.tensor([3.0, 3.0]), learners.generators)  # wild noise: over-rotations
    ref = _compare(learners, 120, tol=3e-5)
    assert int(ref.get(("next", "terminated")).any(-2).sum()) >= 3
    assert ref.get("is_init")[..., 1:, :].any()  # pendulums reset and ran on
    short = make_swingup_env((2, 16), max_steps=50)  # time-outs within the rollout
    short.append_transform(learners.module.make_tensordict_primer())
    ref = _compare(learners, 120, env=short, tol=3e-5)
    assert ref.get(("next", "truncated")).sum() >= 2 * 16 * 2


def test_batched_learners_use_the_native_rollout_and_evaluation():
    learners = BatchedLearners([0, 1], LearnerConfig(trials_per_update=2, epochs=1))
    assert learners.native
    trials = learners.evaluate(steps=400)
    assert trials.shape == (2, 400)
    reference = BatchedLearners([0, 1], LearnerConfig(trials_per_update=2, epochs=1), native=False).evaluate(steps=400)
    torch.testing.assert_close(trials.get(("next", "reward")), reference.get(("next", "reward")), atol=1e-5, rtol=1e-5)
