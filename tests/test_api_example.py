"""docs/api.md's Python example (generate -> train -> evaluate -> report) runs as written, in a
temporary run folder, and prints the lines the page shows (numbers aside)."""

import contextlib
import hashlib
import io
import json
import re
from pathlib import Path

from attclf.policies.checkpoint import load_net

DOC = Path(__file__).parents[1] / "docs" / "api.md"
ROOT_LINE = 'root = Path("runs/api")'
NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:e-?\d+)?")
KINDS = {"att-clf-state": "att_clf_state", "att-clf-image": "att_clf_image"}


def blocks(kind: str) -> list[str]:
    return re.findall(rf"```{kind}\n(.*?)```", DOC.read_text(), flags=re.S)


def shape(text: str) -> list[str]:
    """Lines with every number replaced and runs of spaces collapsed (the layout, not the values)."""
    return [" ".join(NUMBER.sub("#", line).split()) for line in text.strip().splitlines()]


def test_the_api_example_generates_trains_evaluates_and_reports(tmp_path):
    (code,) = blocks("python")
    assert code.count(ROOT_LINE) == 1, "the example must name its run folder in one line the test can redirect"
    code = code.replace(ROOT_LINE, f"root = Path({str(tmp_path)!r})")
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, str(DOC), "exec"), {})

    results = json.loads((tmp_path / "results.json").read_text())
    assert list(results["controllers"]) == ["clf", *KINDS]
    assert results["suite"]["episodes"] == 2 and results["suite"]["steps"] == 20
    for name, c in results["controllers"].items():
        assert [ep["seed"] for ep in c["episodes"]] == [1_000_000, 1_000_001], name
        assert all(ep["steps"] == 20 for ep in c["episodes"]), name
    for name, kind in KINDS.items():  # each policy drove from the checkpoint its training wrote
        path = tmp_path / "train" / kind / "best.pt"
        assert load_net(path, kind).config.kind == kind
        assert results["controllers"][name]["spec"]["checkpoint_sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()

    table = (tmp_path / "table1.md").read_text()
    for row, obs in (("CLF", "State"), ("att-CLF (state)", "State"), ("att-CLF (image)", "Image")):
        assert f"| {row} | {obs} | " in table and f"| {row} | {obs} | — |" not in table, row

    (shown,) = (b for b in blocks("text") if b.startswith("data: "))
    assert shape(out.getvalue().replace(str(tmp_path), "runs/api")) == shape(shown)
