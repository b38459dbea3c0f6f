"""Every ```python block of the README runs as written (from the repository's root, as a user would)."""
import os
import re
import warnings
from pathlib import Path

import pytest
import torch

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def python_blocks() -> list[str]:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.DOTALL)
    assert blocks, "README.md has no ```python block"
    return blocks


def test_the_readme_has_no_unfilled_placeholder():
    text = README.read_text()
    assert "{{" not in text and "}}" not in text, re.findall(r"\{\{\w+\}\}", text)


@pytest.mark.parametrize("index", range(len(python_blocks())))
def test_a_readme_python_block_runs(index, monkeypatch, capsys):
    monkeypatch.chdir(ROOT)  # the README's paths are relative to the checkout
    namespace = {"__name__": f"readme_block_{index}"}
    filename = f"{README}:block{index}"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        exec(compile(python_blocks()[index], filename, "exec"), namespace)
    # The example warns of nothing of its own (warnings from inside the libraries it calls are theirs).
    own = [f"line {w.lineno}: {w.category.__name__}: {w.message}" for w in caught if w.filename == filename]
    assert not own, own
    printed = capsys.readouterr().out
    assert printed.strip(), "each README example prints what it shows"
    # A printed number that the README shows in a trailing comment is what the block prints.
    for line in python_blocks()[index].splitlines():
        shown = re.search(r"print\(.*\)\s*#\s*(-?\d+\.\d+)\s*$", line)
        if shown:
            assert shown.group(1) in printed, (line, printed)
