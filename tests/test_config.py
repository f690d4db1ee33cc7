"""attclf.config: dataclass fields as command-line flags."""

from __future__ import annotations

import contextlib
import dataclasses
import io

import pytest

from attclf.config import ArgumentParser, add_dataclass_args, dataclass_from_args


@dataclasses.dataclass(frozen=True)
class _Share:
    """A config whose field help holds a percent sign.

    Attributes:
        share: fraction of roads (~3.5 % of them by default).
        name: a label.
    """

    share: float = 0.035
    name: str = "x"


def test_a_percent_sign_in_a_field_help_prints_in_the_help_text():
    parser = ArgumentParser(prog="t")
    add_dataclass_args(parser, _Share)
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        parser.parse_args(["--help"])
    assert "~3.5 % of them" in out.getvalue()
    assert dataclass_from_args(parser.parse_args(["--share", "0.1"]), _Share) == _Share(share=0.1)


@pytest.mark.parametrize("kind", ["expert", "perception"])
def test_attclf_generate_prints_the_help_of_either_kind(kind):
    from attclf import cli

    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
        cli.run_subcommand("generate", ["--kind", kind, "--help"])
    assert out.getvalue().startswith("usage: attclf generate")
    own_flag = "--frames-per-road" if kind == "perception" else "--episodes"
    assert own_flag in out.getvalue()
