"""Marks the suite's slow tests ``slow``.

``make test`` runs every test; ``make test-oldest`` (the oldest supported torchrl /
tensordict pair, the second leg of ``.ci/run``) only the others, ``pytest -m "not slow"``.
Slow here: the end-to-end runs of a recipe, in a subprocess or on Ray, and the PPO
recipe's training runs (5-35 s each); the TorchRL pieces they use run in the fast
tests too (modules, envs, losses, buffers, loggers, a PPO pipeline, the README).
They are named here, by file or by test, so that the test files need no marks.
"""
import pytest

SLOW_FILES = {"test_recipe.py", "test_sweep.py"}
SLOW_TESTS = {
    "test_play.py": {"test_play_on_the_command_line_exits_2_on_a_bad_file", "test_the_scores_are_the_balance_tests_of_the_run"},
    "test_ppo_pomdp.py": {"test_all_cores_on_pendulum_without_velocity", "test_discrete_actions_and_learnt_tau_on_cartpole"},
}


def pytest_collection_modifyitems(items):
    for item in items:
        name = item.path.name
        if name in SLOW_FILES or getattr(item, "originalname", item.name) in SLOW_TESTS.get(name, ()):
            item.add_marker(pytest.mark.slow)
