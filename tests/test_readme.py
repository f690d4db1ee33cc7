"""The README's code runs as written."""

import re
from pathlib import Path


def test_readme_example_runs():
    text = (Path(__file__).parents[1] / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "README has no python example"
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)
    assert namespace["k1"].grad is not None and namespace["c1"].grad is not None


def test_readme_first_screen_gives_the_two_commands():
    head = "\n".join((Path(__file__).parents[1] / "README.md").read_text().splitlines()[:25])
    assert "make demo" in head and "make test" in head
