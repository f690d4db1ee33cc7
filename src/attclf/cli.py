"""The ``attclf`` command: ``attclf <subcommand> [flags]``.

Each subcommand lives in its own module as ``main(argv) -> int``; this file only dispatches,
importing lazily so ``attclf --help`` stays fast.
"""

from __future__ import annotations

import importlib
import sys

# subcommand -> ("module:function", one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("attclf.demo:main", "closed-loop CLF-QP lane keeping on a few random roads (state known)"),
    "contact-sheet": ("attclf.sim.contact_sheet:main", "render a PNG grid of random camera scenes"),
    "generate": ("attclf.commands.generate:main", "generate an NMPC-labelled guided dataset"),
    "train": ("attclf.commands.train:main", "train a policy by imitation"),
    "evaluate": ("attclf.commands.evaluate:main", "closed-loop evaluation of controllers over a fixed suite"),
    "reproduce": ("attclf.reproduce:main", "data, training, evaluation and report in one run"),
    "drive": ("attclf.drive:main", "one closed-loop drive saved as a video"),
    "report": ("attclf.report:main", "tables, figures and report.html for a run folder"),
    "export": ("attclf.commands.export:main", "a trained policy as ONNX and torch.export, QP inside, verified"),
}


def _usage() -> str:
    lines = ["usage: attclf <subcommand> [flags]", "", "subcommands:"]
    lines += [f"  {name:<14} {help_}" for name, (_, help_) in SUBCOMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"attclf: unknown subcommand {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    target = SUBCOMMANDS[name][0]
    module_name, func_name = target.split(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and module_name.startswith(exc.name):
            print(f"attclf: subcommand {name!r} is not available in this version", file=sys.stderr)
            return 2
        raise
    return int(getattr(module, func_name)(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
