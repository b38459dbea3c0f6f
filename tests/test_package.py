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
