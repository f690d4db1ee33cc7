"""Typed dataclass configs turned into command-line flags, one flag per field.

``add_dataclass_args(parser, Cfg)`` adds ``--field-name`` for every field of ``Cfg``
(its docstring ``Attributes:`` entry as help); ``dataclass_from_args(ns, Cfg)`` builds the
config back. Nested dataclass fields become ``--outer.inner`` flags. :class:`ArgumentParser`
reports a bad flag as one line, like every other user error of the ``attclf`` command.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from typing import Any, TypeVar

T = TypeVar("T")


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose errors are one line (``prog: error: ...``) and exit code 2."""

    def error(self, message: str) -> typing.NoReturn:
        text = " ".join(message.split())
        # argparse says "argument --flag: problem"; the flag leads the line.
        if text.startswith("argument ") and ": " in text:
            text = text[len("argument "):]
        self.exit(2, f"{self.prog}: error: {text} (see {self.prog} --help)\n")


def _field_help(cls: type) -> dict[str, str]:
    doc = cls.__doc__ or ""
    out: dict[str, str] = {}
    in_attrs = False
    current = None
    for line in doc.splitlines():
        stripped = line.strip()
        if stripped.startswith("Attributes:"):
            in_attrs = True
            continue
        if not in_attrs:
            continue
        if ":" in stripped and not stripped.startswith(" ") and stripped.split(":")[0].isidentifier():
            current, text = stripped.split(":", 1)
            out[current] = text.strip()
        elif stripped and current:
            out[current] += " " + stripped
        elif not stripped and current:
            current = None
    return out


def _parse_bool(text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean, got {text!r}")


def add_dataclass_args(parser: argparse.ArgumentParser, cls: type, prefix: str = "") -> None:
    """Add one ``--prefix.name`` flag per field of the dataclass ``cls`` (recursively)."""
    hints = typing.get_type_hints(cls)
    helps = _field_help(cls)
    for f in dataclasses.fields(cls):
        if not f.init or f.name.startswith("_"):
            continue
        tp = hints[f.name]
        name = prefix + f.name
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            add_dataclass_args(parser, tp, prefix=name + ".")
            continue
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        flag = "--" + name.replace("_", "-")
        # argparse %-formats help strings: a literal percent sign in a docstring is doubled.
        text = f"{helps.get(f.name, '')} (default: {default!r})".replace("%", "%%")
        kwargs: dict[str, Any] = {"dest": name, "default": argparse.SUPPRESS, "help": text}
        origin = typing.get_origin(tp)
        args = typing.get_args(tp)
        if origin in (typing.Union, types.UnionType) and type(None) in args:  # Optional[X] and X | None
            tp = next(a for a in args if a is not type(None))
            origin, args = typing.get_origin(tp), typing.get_args(tp)
        if tp is bool:
            kwargs["type"] = _parse_bool
            kwargs["metavar"] = "BOOL"
        elif origin is tuple:
            kwargs["type"] = args[0]
            kwargs["nargs"] = "+" if (len(args) == 2 and args[1] is Ellipsis) else len(args)
        elif origin is typing.Literal:
            kwargs["choices"] = list(args)
            kwargs["type"] = type(args[0])
        elif tp in (int, float, str):
            kwargs["type"] = tp
        else:
            continue  # not expressible as a flag; keep the default
        parser.add_argument(flag, **kwargs)


def dataclass_from_args(ns: argparse.Namespace, cls: type[T], prefix: str = "", base: T | None = None) -> T:
    """Build ``cls`` from parsed flags; fields not given keep ``base``'s (or the default)."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls.__name__} is not a dataclass")
    values = vars(ns)
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if not f.init or f.name.startswith("_"):
            continue
        name = prefix + f.name
        tp = hints[f.name]
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            inner_base = getattr(base, f.name) if base is not None else None
            kwargs[f.name] = dataclass_from_args(ns, tp, prefix=name + ".", base=inner_base)
        elif name in values:
            v = values[name]
            kwargs[f.name] = tuple(v) if isinstance(v, list) else v
        elif base is not None:
            kwargs[f.name] = getattr(base, f.name)
    return cls(**kwargs)
