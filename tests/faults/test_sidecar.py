"""The evaluation's resume sidecar is checked when read: a malformed row (a string value, too
few steps, an implausible |d|, another seed) is refused naming the file, the line and the
field before any episode runs; rows of another suite are not reused, and the run says so."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from attclf.control.clf_qp import CLFQPConfig, CLFQPController
from attclf.evaluation import EvaluateConfig, EvaluationError, SuiteConfig, evaluate, runner
from attclf.evaluation.sidecar import RECORD_VERSION

SUITE = SuiteConfig(episodes=2, steps=3)


class Stops(CLFQPController):
    """The classical CLF-QP, except that episode ``seed`` raises while the file ``flag`` exists."""

    def __init__(self, seed: int, flag: str) -> None:
        super().__init__(CLFQPConfig())
        self.stop_seed, self.flag = seed, flag

    def describe(self) -> dict:
        return {"kind": "stops"}

    def reseed(self, seed: int) -> None:
        if seed == self.stop_seed and Path(self.flag).exists():
            raise KeyboardInterrupt


@pytest.fixture()
def sidecar(tmp_path) -> tuple[Path, Stops]:
    """results.json's sidecar holding episode 0 of controller "c" (episode 1 was interrupted)."""
    flag = tmp_path / "stop"
    flag.touch()
    ctrl = Stops(SUITE.seeds[1], str(flag))
    out = tmp_path / "results.json"
    with pytest.raises(KeyboardInterrupt):
        evaluate({"c": ctrl}, SUITE, EvaluateConfig(output=str(out), workers=1, progress=False))
    flag.unlink()
    partial = runner.partial_path_for(out)
    rows = partial.read_text().splitlines()
    assert len(rows) == 1 and json.loads(rows[0])["schema"] == RECORD_VERSION
    return partial, ctrl


def _edit(partial: Path, change) -> None:
    row = json.loads(partial.read_text())
    change(row)
    partial.write_text(json.dumps(row) + "\n")


def _resume(partial: Path, ctrl, monkeypatch, suite=SUITE) -> list[int]:
    ran: list[int] = []
    episode = runner.run_episode
    monkeypatch.setattr(runner, "run_episode", lambda c, e, seed, **kw: ran.append(seed) or episode(c, e, seed, **kw))
    out = str(partial).removesuffix(".partial.jsonl")
    evaluate({"c": ctrl}, suite, EvaluateConfig(output=out, workers=1, progress=False))
    return ran


@pytest.mark.parametrize(("change", "field"), [
    (lambda r: r["record"]["abs_d"].__setitem__(1, "0.1"), r"record.abs_d: step 1's value '0.1'"),
    (lambda r: r["record"].__setitem__("abs_d", r["record"]["abs_d"][:1]), r"record.abs_d: 1 steps, the suite has 3"),
    (lambda r: r["record"]["abs_d"].__setitem__(0, 5.0), r"record.abs_d: step 0's value 5.0 .* in \[0, 4\]"),
    (lambda r: r.__setitem__("seed", 7), r"seed: 7, episode 0 of the suite has seed 1000000"),
    (lambda r: r["record"].__setitem__("interventions", "2"), r"record.interventions"),
    (lambda r: r.__setitem__("schema", 1), r"schema: 1"),
])
def test_a_malformed_row_is_refused_before_any_episode(sidecar, monkeypatch, change, field):
    partial, ctrl = sidecar
    _edit(partial, change)
    ran: list[int] = []
    with pytest.raises(EvaluationError, match=rf"{partial}, line 1: {field}") as info:
        ran = _resume(partial, ctrl, monkeypatch)
    assert ran == [] and len(str(info.value).splitlines()) == 1


def test_clean_rows_resume_and_say_what_is_kept(sidecar, monkeypatch, capsys):
    partial, ctrl = sidecar
    with partial.open("a") as f:
        f.write('{"key": "cut sh')  # an interrupted write
    assert _resume(partial, ctrl, monkeypatch) == [SUITE.seeds[1]]
    err = capsys.readouterr().err
    assert "1 episode record(s) kept" in err and "1 line cut short" in err


def test_rows_of_another_suite_are_not_reused_and_the_run_says_so(sidecar, monkeypatch, capsys):
    partial, ctrl = sidecar
    longer = SuiteConfig(episodes=2, steps=4)
    assert _resume(partial, ctrl, monkeypatch, longer) == longer.seeds
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "0 episode record(s) kept" in err[0] and "1 written for another controller or suite" \
        in err[0], err
