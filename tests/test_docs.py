"""Doc check: every ``attclf ...`` command in README.md, docs/*.md and the subcommands' ``--help``
parses with the real argument parser (nothing runs past the parse), every ``attclf.*`` name and
python import in the docs resolves, every script the docs run exists, and every checkpoint
path follows the run-folder layout that ``attclf reproduce`` and ``attclf train`` write."""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import re
import shlex
from pathlib import Path

import pytest

from attclf import cli
from attclf.methods import POLICY_KINDS

ROOT = Path(__file__).parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
# Placeholders the docs write for a value, and what stands in for them in the parse.
PLACEHOLDERS = {"KIND": "att_clf_image", "N": "2", "NAME": "clf", "PATH": "x.pt", "DIR": "out"}
NUMBERS = {"one": 1, "two": 2, "three": 3, "four": 4, "five": 5, "six": 6, "seven": 7}


class Parsed(BaseException):
    """Raised in place of running a subcommand once its flags have parsed."""


def _code_blocks(text: str) -> list[str]:
    return re.findall(r"^```[a-z]*\n(.*?)^```", text, flags=re.S | re.M)


def _inline(text: str) -> list[str]:
    prose = re.sub(r"^```[a-z]*\n.*?^```", "", text, flags=re.S | re.M)
    return re.findall(r"`([^`\n]+)`", prose)


def _block_commands(block: str) -> list[str]:
    joined = re.sub(r"\\\n\s*", " ", block)
    out = []
    for line in joined.splitlines():
        line = re.sub(r"^\s*(\$\s*)?(/usr/bin/time -v\s+)?", "", line).split(" #")[0].strip()
        if line.startswith("attclf "):
            out.append(line)
    return out


def commands_in(text: str) -> list[str]:
    """The ``attclf ...`` command lines in the code blocks of a markdown text."""
    return [c for b in _code_blocks(text) for c in _block_commands(b)]


def mentions_in(text: str) -> list[str]:
    """Inline ``attclf ...`` spans: a subcommand, often with some of its flags (not a whole call)."""
    return [s for s in _inline(text) if re.match(r"attclf [a-z][\w-]*( |$)", s)]


def concrete(command: str) -> list[list[str]]:
    """argv lists for a documented command: ``a|b`` alternatives each, optional ``[...]``
    groups included, ``{a,b}`` the first, placeholders filled in."""
    command = command.replace("[", "").replace("]", "").replace(" ...", "")
    command = re.sub(r"\{([^,}]+)[^}]*\}", r"\1", command)
    command = re.sub(r"<[^>]+>", "X", command)
    alternatives = re.findall(r"\S*\|\S*", command)
    variants = [command]
    if alternatives:
        variants = [command.replace(alternatives[0], alt) for alt in alternatives[0].split("|")]
    return [[PLACEHOLDERS.get(w, w) for w in shlex.split(v)][1:] for v in variants]


def parse_only(argv: list[str], monkeypatch) -> None:
    """Run ``attclf argv`` up to its argument parse; fail on a parse error."""
    original = argparse.ArgumentParser.parse_args

    def parse_then_stop(self, args=None, namespace=None):
        original(self, args, namespace)
        raise Parsed

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            cli.run_subcommand(argv[0], argv[1:])
        except Parsed:
            return
        except SystemExit as exc:
            assert exc.code in (0, None), f"attclf {shlex.join(argv)}: {err.getvalue().strip()}"
            return
    pytest.fail(f"attclf {shlex.join(argv)} ran past its argument parse")


def parser_of(name: str, monkeypatch, argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The argument parser subcommand ``name`` parses its flags with, given ``argv`` (a flag such
    as ``attclf generate --kind perception`` picks another parser)."""
    seen = []

    def capture(self, args=None, namespace=None):
        seen.append(self)
        raise Parsed

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", capture)
    with contextlib.suppress(Parsed):
        cli.run_subcommand(name, list(argv or []))
    monkeypatch.undo()
    return seen[-1]


def help_text(name: str, monkeypatch) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
        cli.run_subcommand(name, ["--help"])
    return out.getvalue()


DOC_COMMANDS = sorted({(p.name, c) for p in DOCS for c in commands_in(p.read_text())})
DOC_MENTIONS = sorted({(p.name, c) for p in DOCS for c in mentions_in(p.read_text())})


def test_the_docs_name_commands_at_all():
    assert len(DOC_COMMANDS) >= 5 and {c.split()[1] for _, c in DOC_COMMANDS} >= {"train", "evaluate", "export"}
    assert len(DOC_MENTIONS) > 20


@pytest.mark.parametrize("doc, mention", DOC_MENTIONS)
def test_every_mentioned_subcommand_and_flag_exists(doc, mention, monkeypatch):
    words = mention.split()
    assert words[1] in cli.SUBCOMMANDS, f"{doc}: no subcommand {words[1]!r} in {mention!r}"
    kind = words[words.index("--kind"):words.index("--kind") + 2] if "--kind" in words else []
    options = parser_of(words[1], monkeypatch, kind)._option_string_actions
    for k, word in enumerate(words[2:], start=2):
        flag = re.split(r"[=\]]", word.strip("["))[0]
        if not flag.startswith("--") or flag == "--flag":  # "--flag value": the docs' placeholder
            continue
        assert flag in options, f"{doc}: {mention!r}: attclf {words[1]} has no flag {flag}"
        choices = options[flag].choices
        if choices and k + 1 < len(words) and not words[k + 1].startswith("-"):
            values = words[k + 1].strip("[]").split("|")
            assert set(values) <= set(map(str, choices)), f"{doc}: {mention!r}: {flag} takes {sorted(choices)}"


@pytest.mark.parametrize("doc, command", DOC_COMMANDS)
def test_every_documented_command_parses(doc, command, monkeypatch):
    assert command.split()[1] in cli.SUBCOMMANDS, f"{doc}: unknown subcommand in {command!r}"
    for argv in concrete(command):
        parse_only(argv, monkeypatch)


@pytest.mark.parametrize("name", sorted(cli.SUBCOMMANDS))
def test_the_examples_in_every_help_text_parse(name, monkeypatch):
    """The ``--help`` text and the subcommand module's docstring (part of it is the help)."""
    text = help_text(name, monkeypatch)
    assert text.startswith("usage: attclf " + name)
    text += importlib.import_module(cli.SUBCOMMANDS[name][0].split(":")[0]).__doc__ or ""
    for command in _block_commands(text):
        for argv in concrete(command):
            parse_only(argv, monkeypatch)
    for path in checkpoint_paths(text):
        check_checkpoint_path(path, f"attclf {name} --help")


def checkpoint_paths(text: str) -> list[str]:
    return re.findall(r"(?:[\w./{},<>-]+/)?[\w{},<>-]+\.pt\b", text)


def check_checkpoint_path(path: str, where: str) -> None:
    """``best.pt`` / ``last.pt`` (what ``attclf train`` writes) or ``perception.pt`` (a perception
    stage); under ``runs/<run>/`` the layout ``attclf reproduce`` writes:
    ``runs/<run>/train/<kind>/`` and ``runs/<run>/train/perception[@k]/``."""
    name = Path(path).name
    assert name in ("best.pt", "last.pt", "perception.pt"), f"{where}: {path} is not a checkpoint attclf writes"
    parts = Path(path).parts
    if name == "perception.pt":
        assert parts[0] != "runs" or (len(parts) == 5 and parts[2] == "train" and parts[3].startswith("perception")), (
            f"{where}: {path} is not runs/<run>/train/perception[@k]/perception.pt")
        return
    if parts[0] == "runs":
        kinds = re.findall(r"[a-z][a-z0-9_]*", parts[3]) if len(parts) == 5 else []
        assert len(parts) == 5 and parts[2] == "train" and kinds and set(kinds) <= set(POLICY_KINDS), (
            f"{where}: {path} is not runs/<run>/train/<kind>/{parts[-1]} (kinds {list(POLICY_KINDS)})")


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_checkpoint_paths_follow_the_run_folder_layout(doc):
    for path in checkpoint_paths(doc.read_text()):
        check_checkpoint_path(path, doc.name)


def _resolve(dotted: str) -> bool:
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        try:
            for attr in parts[cut:]:
                obj = getattr(obj, attr)
        except AttributeError:
            return False
        return True
    return False


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_names_and_imports_in_the_docs_resolve(doc):
    text = doc.read_text()
    names = {m for s in _inline(text) for m in re.findall(r"\battclf(?:\.\w+)+", s)}
    for block in _code_blocks(text):
        for module, what in re.findall(r"^\s*from (attclf[\w.]*) import \(?([\w, ]+)", block, flags=re.M):
            names |= {f"{module}.{n.strip()}" for n in what.split(",") if n.strip()}
        names |= set(re.findall(r"^\s*import (attclf[\w.]*)", block, flags=re.M))
        names |= set(re.findall(r"python -m (attclf[\w.]*)", block))
    missing = sorted(n for n in names if not _resolve(n))
    assert not missing, f"{doc.name} names what does not exist: {missing}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_scripts_the_docs_run_exist(doc):
    scripts = re.findall(r"python\S* ((?:benchmarks|scripts|examples)/[\w/.-]+\.py)", doc.read_text())
    missing = [s for s in scripts if not (ROOT / s).is_file()]
    assert not missing, f"{doc.name} runs scripts that do not exist: {missing}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_counts_of_policy_kinds_are_right(doc):
    for word in re.findall(r"\b(\w+) policy kinds\b", doc.read_text()):
        if word in NUMBERS:
            assert NUMBERS[word] == len(POLICY_KINDS), f"{doc.name}: '{word} policy kinds', there are {len(POLICY_KINDS)}"
