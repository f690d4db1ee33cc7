"""The README's code runs as written and prints what the README shows."""

import contextlib
import io
import re
from pathlib import Path

import numpy as np

README = Path(__file__).parents[1] / "README.md"
NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:e-?\d+)?")


def blocks(kind: str) -> list[str]:
    return re.findall(rf"```{kind}\n(.*?)```", README.read_text(), flags=re.S)


def test_every_readme_python_block_runs_and_the_gradients_reach_the_attention():
    code = blocks("python")
    assert code, "README has no python example"
    for block in code:
        namespace: dict = {}
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(compile(block, "README.md", "exec"), namespace)
        if "k1" in namespace:  # the att-CLF example: the CLF row binds, so d u / d(k1, k2, c1) != 0
            grads = [namespace[name].grad for name in ("k1", "k2", "c1")]
            assert all(g is not None and float(g.abs().min()) > 1e-3 for g in grads), grads
            shown = next(b for b in blocks("text") if b.startswith("u = "))
            printed = [float(x) for x in NUMBER.findall(out.getvalue().split("=", 1)[1])]
            expected = [float(x) for x in NUMBER.findall(shown.split("=", 1)[1])]
            np.testing.assert_allclose(printed, expected, atol=2e-4)


def test_readme_first_screen_gives_the_two_commands():
    head = "\n".join(README.read_text().splitlines()[:25])
    assert "make demo" in head and "make test" in head
