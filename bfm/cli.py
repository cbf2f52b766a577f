"""The ``bfm`` command line: ``bfm GROUP COMMAND [options]``; every command has ``--help``.

Each command is a typed function; tyro builds its parser from the signature and docstring.
"""

from __future__ import annotations

import sys
from collections.abc import Callable

import tyro

from bfm.commands import assets_cmd, demo_cmd, eval_cmd, motions_cmd, report_cmd, retarget_cmd, train_cmd

Command = Callable[..., object]


def _registry() -> dict[str, dict[str, Command] | Command]:
    """The command table: a group of commands, or a single command."""
    return {
        "assets": {"fetch": assets_cmd.fetch},
        "motions": {
            "list": motions_cmd.list_clips, "show": motions_cmd.show,
            "import": motions_cmd.import_clip, "export": motions_cmd.export_clip,
        },
        "demo": {"track": demo_cmd.track},
        "retarget": retarget_cmd.bvh,
        "retarget-human": retarget_cmd.human,
        "train": train_cmd.COMMANDS,
        "eval": eval_cmd.COMMANDS,
        "report": report_cmd.COMMANDS,
        "tsne": report_cmd.tsne,
    }


def _usage(groups: dict[str, dict[str, Command] | Command]) -> str:
    lines = ["usage: bfm GROUP COMMAND [--help]  (or bfm COMMAND for single commands)", "",
             "BFM Studio's command line. Groups and commands:"]
    for group, commands in groups.items():
        if callable(commands):
            summary = (commands.__doc__ or "").strip().splitlines()[0] if commands.__doc__ else ""
            lines.append(f"  {'bfm ' + group:22s} {summary}")
            continue
        for name, fn in commands.items():
            summary = (fn.__doc__ or "").strip().splitlines()[0] if fn.__doc__ else ""
            lines.append(f"  {'bfm ' + group + ' ' + name:22s} {summary}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    groups = _registry()
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage(groups))
        return 0
    group = groups.get(argv[0])
    if group is None:
        print(f"bfm: unknown group '{argv[0]}'\n\n{_usage(groups)}", file=sys.stderr)
        return 2
    if callable(group):
        fn, prog, rest = group, f"bfm {argv[0]}", argv[1:]
    else:
        if len(argv) < 2 or argv[1] in ("-h", "--help"):
            print(_usage({argv[0]: group}))
            return 0
        fn = group.get(argv[1])
        if fn is None:
            print(f"bfm: unknown command '{argv[0]} {argv[1]}'\n\n{_usage({argv[0]: group})}", file=sys.stderr)
            return 2
        prog, rest = f"bfm {argv[0]} {argv[1]}", argv[2:]
    from bfm.assets import AssetError
    from bfm.interface import MaskError
    from bfm.motion.clip import ClipError

    try:
        result = tyro.cli(fn, args=rest, prog=prog)
    except (AssetError, ClipError, MaskError, FileNotFoundError, KeyError, ValueError) as exc:
        message = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"{prog}: error: {message}", file=sys.stderr)
        return 1
    return int(result) if isinstance(result, int) else 0


if __name__ == "__main__":
    raise SystemExit(main())
