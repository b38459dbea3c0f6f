"""The suite's fixtures and marks.

The torch paths: a test run with the ``paths`` fixture runs twice, the second time marked ``torch_paths``
with ``CTRNN_TORCHRL_NATIVE=0``: the paths a CUDA tensor or a machine without a C compiler takes
(``_FusedScan``, the cell's loop, the loss module and ``torch.optim.Adam``, ``env.rollout``, NumPy's
pendulum), which the native kernels replace wherever they are built. ``pytest -m torch_paths`` runs them alone.

The native kernels: where they fail to build, their tests skip and the rest runs on the torch paths; with
``CTRNN_TORCHRL_REQUIRE_NATIVE=1`` (``make test`` sets it) the suite stops at once instead, so that CI cannot
pass on the slow paths unseen.

The slow tests, marked ``slow``: ``make test`` runs every test; ``make test-oldest`` (the oldest supported
torchrl / tensordict pair, the second leg of ``.ci/run``) only the others, ``pytest -m "not slow"``.
Slow here: the end-to-end runs of a recipe, in a subprocess or on Ray, and the PPO and SAC recipes'
training runs (5-35 s each); the TorchRL pieces they use run in the fast tests too (modules, envs, losses,
buffers, loggers, a PPO pipeline, the README). They are named here, by file or by test, so that the test
files need no marks.
"""
import os
import warnings

import pytest

from ctrnn_torchrl import _native

SLOW_FILES = {"test_recipe.py", "test_sweep.py"}
SLOW_TESTS = {
    "test_play.py": {"test_play_on_the_command_line_exits_2_on_a_bad_file", "test_the_scores_are_the_balance_tests_of_the_run"},
    "test_ppo_pomdp.py": {"test_all_cores_on_pendulum_without_velocity", "test_discrete_actions_and_learnt_tau_on_cartpole"},
    "test_sac_pomdp.py": {"test_each_core_runs_end_to_end_and_writes_its_files"},
    "test_peers.py": {"test_the_peer_writes_the_fields_the_report_reads_beside_the_recipe"},
    "test_package.py": {"test_the_wheel_holds_the_recipes_and_the_shipped_controller_and_installs_them"},
    "test_agents.py": {"test_a_swingup_run_killed_and_resumed_ends_as_one_never_interrupted",
                       "test_a_gymnasium_run_killed_and_resumed_loses_and_repeats_no_log_row",
                       "test_a_signal_checkpoints_and_exits_leaving_no_finished_looking_outputs",
                       "test_a_core_of_ones_own_is_one_file_and_one_registration_and_trains_both_agents"},
}

#: Docstring examples of what needs torchrl >= 0.15 (skipped on 0.14, where the code raises ImportError naming it).
NEEDS_TORCHRL_015 = {"ctrnn_torchrl.envs.transforms.last_action_transforms"}

#: Docstring examples of the optional extras' modules, by the package each needs (skipped where it is not
#: installed, as in ``make test-oldest``, which installs the ``test`` extra only).
NEEDS_PACKAGE = {"ctrnn_torchrl/analysis/aggregate.py": "rliable", "ctrnn_torchrl/modules/cfc.py": "ncps"}


def pytest_configure(config):
    """``CTRNN_TORCHRL_REQUIRE_NATIVE=1``: no run without the native kernels (a failed build fails the suite)."""
    if os.environ.get("CTRNN_TORCHRL_REQUIRE_NATIVE") == "1" and not _native.available():
        raise pytest.UsageError("CTRNN_TORCHRL_REQUIRE_NATIVE=1 and the native kernels are not available (they did "
                                "not build, or CTRNN_TORCHRL_NATIVE=0): the suite would test the torch paths only")


def _missing(package: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(package) is None


def pytest_collection_modifyitems(config, items):
    from ctrnn_torchrl.envs.transforms import LastAction

    root = config.rootpath
    for item in items:
        relative = item.path.relative_to(root).as_posix() if item.path.is_relative_to(root) else ""
        needed = NEEDS_PACKAGE.get(relative)
        if needed is not None and _missing(needed):
            item.add_marker(pytest.mark.skip(reason=f"needs {needed} (an optional extra)"))
        name = item.path.name
        if name in SLOW_FILES or getattr(item, "originalname", item.name) in SLOW_TESTS.get(name, ()):
            item.add_marker(pytest.mark.slow)
        if LastAction is None and item.name in NEEDS_TORCHRL_015:
            item.add_marker(pytest.mark.skip(reason="needs torchrl >= 0.15 (LastAction)"))


@pytest.fixture(params=["native", pytest.param("torch", marks=pytest.mark.torch_paths)])
def paths(request) -> str:
    """``"native"``, then ``"torch"`` (native kernels off)."""
    return request.param


@pytest.fixture(autouse=True)
def _torch_paths(request, monkeypatch):
    """For a test marked ``torch_paths``: ``CTRNN_TORCHRL_NATIVE=0`` and the kernels unloaded while it runs."""
    if request.node.get_closest_marker("torch_paths") is None:
        yield
        return
    monkeypatch.setenv("CTRNN_TORCHRL_NATIVE", "0")
    monkeypatch.setattr(_native, "_tried", False)  # library() reads the switch again (and says so once)
    monkeypatch.setattr(_native, "_lib", None)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "ctrnn_torchrl: CTRNN_TORCHRL_NATIVE=0")
        assert not _native.available()
        yield
