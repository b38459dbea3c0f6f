"""The package as a user sees it installed: its licence, its metadata and its version."""
from importlib import metadata
from pathlib import Path

import ctrnn_torchrl

ROOT = Path(__file__).resolve().parents[1]


def test_the_licence_is_mit_in_the_file_and_the_metadata():
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "Copyright (c) the ctrnn-torchrl authors" in text
    meta = metadata.metadata("ctrnn-torchrl")
    assert meta["License-Expression"] == "MIT"
    assert "LICENSE" in meta.get_all("License-File")


def test_the_metadata_names_the_authors_classifiers_and_keywords():
    meta = metadata.metadata("ctrnn-torchrl")
    assert meta["Author"] == "the ctrnn-torchrl authors"
    classifiers = meta.get_all("Classifier")
    assert "Intended Audience :: Science/Research" in classifiers
    assert "Topic :: Scientific/Engineering :: Artificial Intelligence" in classifiers
    assert {"torchrl", "reinforcement-learning", "ctrnn"} <= set(meta["Keywords"].split(","))


def test_version_is_written_in_one_place_and_is_the_installed_ones():
    assert ctrnn_torchrl.__version__ == metadata.version("ctrnn-torchrl")
    assert "__version__" in ctrnn_torchrl.__all__
    # pyproject.toml takes it from _version.py: no second copy to drift
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert 'dynamic = ["version"]' in pyproject and "\nversion =" not in pyproject.split("[tool.setuptools.dynamic]")[0]


SCRIPTS = ("ctrnn-swingup", "ctrnn-play", "ctrnn-sweep", "ctrnn-ppo", "ctrnn-sac", "ctrnn-gym")


def test_the_wheel_holds_the_recipes_and_the_shipped_controller_and_installs_them(tmp_path):
    """Built, installed apart from the clone and used from another folder: the console scripts and a named policy."""
    import os
    import subprocess
    import sys
    import zipfile

    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w",
                    str(tmp_path / "dist"), str(ROOT)], check=True, capture_output=True)
    (wheel,) = (tmp_path / "dist").glob("ctrnn_torchrl-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    for name in ("ctrnn_torchrl/recipes/ppo_pomdp.py", "ctrnn_torchrl/recipes/sac_pomdp.py",
                 "ctrnn_torchrl/recipes/pendulum_swingup.py", "ctrnn_torchrl/recipes/play.py",
                 "ctrnn_torchrl/policies/swingup-seed13.pt", "ctrnn_torchrl/_native/kernels.c", "ctrnn_torchrl/py.typed"):
        assert name in names, name
    entry_points = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("entry_points.txt"))).decode()
    assert all(f"{script} = " in entry_points for script in SCRIPTS)
    # installed into a folder of its own (its dependencies are this venv's), then used from elsewhere
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target), str(wheel)],
                   check=True, capture_output=True)
    env = {**os.environ, "PYTHONPATH": str(target)}
    where = tmp_path / "elsewhere"
    where.mkdir()
    help_ = subprocess.run([str(target / "bin" / "ctrnn-ppo"), "--help"], cwd=where, env=env, capture_output=True,
                           text=True, check=True)
    assert "--core" in help_.stdout and "--env-id" in help_.stdout
    code = ("import ctrnn_torchrl; from ctrnn_torchrl import load_policy; p = load_policy('swingup-seed13'); "
            "print(ctrnn_torchrl.__file__); print(p.metadata['seed'])")
    out = subprocess.run([sys.executable, "-c", code], cwd=where, env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    assert out[0].startswith(str(target)) and out[1] == "13"

    # a user's file type-checks against the installed package (py.typed), and the positional trap is caught
    (where / "user.py").write_text(
        "from ctrnn_torchrl import CTRNNModule, make_core\n"
        "from ctrnn_torchrl.agents import Task\n"
        "module: CTRNNModule = CTRNNModule.gru_like(3, 16, in_key='observation', out_key='embed')\n"
        "paper = CTRNNModule(1, 10, context_size=3, output_size=3, feedback=(1, 2))\n"
        "core = make_core('gru', 3, 8, prefix='actor')\n"
        "steps: int = Task('Pendulum-v1', (2,)).episode_steps\n")
    (where / "trap.py").write_text("from ctrnn_torchrl import CTRNNModule\ntrap = CTRNNModule(2, 64, 1)\n")
    (where / "mypy.ini").write_text("[mypy]\nfollow_imports = silent\nignore_missing_imports = True\n"
                                    "[mypy-torch.*,torchrl.*,tensordict.*,numpy.*,gymnasium.*]\nfollow_imports = skip\n")
    mypy = [sys.executable, "-m", "mypy", "--config-file", "mypy.ini", "--cache-dir", str(tmp_path / "mypy")]
    env = {**os.environ, "MYPYPATH": str(target)}
    checked = subprocess.run([*mypy, "user.py"], cwd=where, env=env, capture_output=True, text=True)
    assert checked.returncode == 0, checked.stdout
    trapped = subprocess.run([*mypy, "trap.py"], cwd=where, env=env, capture_output=True, text=True)
    assert trapped.returncode == 1 and 'Too many positional arguments for "CTRNNModule"' in trapped.stdout
