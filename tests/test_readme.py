"""The README's example for using the CTRNN on one's own task runs as written."""
import re
from pathlib import Path

import torch

torch.set_num_threads(1)

README = Path(__file__).resolve().parents[1] / "README.md"
SECTION = "## Using the CTRNN on your own task"


def readme_example() -> str:
    """The first ```python block of the README section :data:`SECTION` (up to the next ``## `` heading)."""
    text = README.read_text()
    start = text.find(f"\n{SECTION}\n")
    assert start >= 0, f"README.md has no section {SECTION!r}"
    section = re.split(r"\n## ", text[start + len(SECTION) + 1 :], maxsplit=1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.DOTALL)
    assert blocks, f"the README section {SECTION!r} has no ```python block"
    return blocks[0]


def test_readme_example_trains_a_policy():
    namespace = {"__name__": "readme_example"}
    exec(compile(readme_example(), f"{README}:{SECTION}", "exec"), namespace)
    learners = namespace["learners"]
    assert learners.trial > 0  # it trained
    assert namespace["episode"]["action"].shape[:2] == (learners.n, learners.config.max_steps)
