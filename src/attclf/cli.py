"""The ``attclf`` command: ``attclf <subcommand> [flags]``.

Each subcommand lives in its own module as ``main(argv) -> int``; this file dispatches,
importing lazily so ``attclf --help`` stays fast, and is the one place where errors become
what the user sees: a user error (:class:`attclf.errors.UserError`, a bad config value, a path
that is missing, a folder, or not writable, a full disk) is one line on stderr and exit code 2; Ctrl-C is
``interrupted; rerun the same command to resume`` and exit code 130. ``ATTCLF_TRACEBACK=1`` in
the environment re-raises instead, for a full traceback.
"""

from __future__ import annotations

import importlib
import os
import sys

from attclf.atomic import is_no_space
from attclf.errors import UserError

# subcommand -> ("module:function", one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("attclf.commands.demo:main", "closed-loop CLF-QP lane keeping on a few random roads (state known)"),
    "contact-sheet": ("attclf.commands.contact_sheet:main", "render a PNG grid of random camera scenes"),
    "generate": ("attclf.commands.generate:main", "generate an NMPC-labelled guided dataset"),
    "train": ("attclf.commands.train:main", "train a policy by imitation"),
    "evaluate": ("attclf.commands.evaluate:main", "closed-loop evaluation of controllers over a fixed suite"),
    "reproduce": ("attclf.commands.reproduce:main", "data, training, evaluation and report in one run"),
    "drive": ("attclf.commands.drive:main", "one closed-loop drive saved as a video"),
    "report": ("attclf.commands.report:main", "tables, figures and report.html for a run folder"),
    "export": ("attclf.commands.export:main", "a trained policy as ONNX and torch.export, QP inside, verified"),
}
INTERRUPTED = "interrupted; rerun the same command to resume"
EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT, the shell's convention
# Ordinary mistakes that arrive as built-in exceptions: config values (dataclass __post_init__),
# paths that are absent, folders, read-only, or already hold a run.
USER_MISTAKES = (UserError, ValueError, FileNotFoundError, FileExistsError, PermissionError, IsADirectoryError,
                 NotADirectoryError)


def _usage() -> str:
    lines = ["usage: attclf <subcommand> [flags]", "", "subcommands:"]
    lines += [f"  {name:<14} {help_}" for name, (_, help_) in SUBCOMMANDS.items()]
    return "\n".join(lines)


def one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line (an OSError as ``reason: path``)."""
    if isinstance(exc, OSError) and exc.strerror and exc.filename is not None:
        text = f"{exc.strerror}: {exc.filename}"
    else:
        text = str(exc) or type(exc).__name__
    return " ".join(text.split())


def _interrupted(exc: BaseException | None) -> bool:
    """Whether ``exc`` is, or was caused by, Ctrl-C (Python wraps a KeyboardInterrupt raised
    while a class body is set up, as in a lazy import, in a RuntimeError)."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


def run_subcommand(name: str, argv: list[str]) -> int:
    """Import and run subcommand ``name``; exceptions propagate (see :func:`main`)."""
    module_name, func_name = SUBCOMMANDS[name][0].split(":")
    module = importlib.import_module(module_name)
    return int(getattr(module, func_name)(argv) or 0)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"attclf: unknown subcommand {name!r}\n\n{_usage()}", file=sys.stderr)
        return EXIT_USER_ERROR
    if os.environ.get("ATTCLF_TRACEBACK") == "1":
        return run_subcommand(name, rest)
    try:
        return run_subcommand(name, rest)
    except SystemExit as exc:  # argparse: --help (0) or a bad flag (2, its one line already printed)
        return exc.code if isinstance(exc.code, int) else int(exc.code is not None)
    except KeyboardInterrupt:
        print(f"attclf {name}: {INTERRUPTED}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except USER_MISTAKES as exc:
        print(f"attclf {name}: error: {one_line(exc)}", file=sys.stderr)
        return EXIT_USER_ERROR
    except OSError as exc:  # a full disk outside an atomic write (a log line, a lock file)
        if not is_no_space(exc):
            raise
        where = f" on {exc.filename}" if getattr(exc, "filename", None) else ""
        print(f"attclf {name}: error: no space left{where}", file=sys.stderr)
        return EXIT_USER_ERROR
    except MemoryError:
        print(f"attclf {name}: error: out of memory; use a smaller configuration", file=sys.stderr)
        return EXIT_USER_ERROR
    except Exception as exc:
        if not _interrupted(exc):
            raise
        print(f"attclf {name}: {INTERRUPTED}", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
