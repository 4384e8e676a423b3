"""The ``pointweave`` command: thin subcommands over the library.

Each subcommand lives in ``pipelines/cli/<name>.py`` and provides ``HELP``,
``add_arguments(parser)`` and ``run(args) -> int``. User errors
(:class:`pointweave.errors.PointWeaveError`) print one line and exit 2, never a traceback.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import signal
import sys
import threading
from pathlib import Path

from pointweave.atomic import committed_count, committed_since
from pointweave.errors import PointWeaveError

# Order is the order `pointweave --help` lists them in.
COMMANDS = ("info", "ingest", "flythrough", "view", "export-ply", "export-splat", "export-dataset", "render", "train",
            "eval", "adapt", "bench")
# commands whose whole result is the one folder or file ``args.output``: done once it is renamed into place
ONE_OUTPUT_COMMANDS = ("ingest",)


# Disk full, quota, read-only file system, no permission: the user's fix, not a bug to trace.
_WRITE_ERRORS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM}


def _terminate(signum, frame) -> None:
    raise KeyboardInterrupt


class _Parser(argparse.ArgumentParser):
    """argparse, but a bad option is one line (which option, its range, the value), not the usage block."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="pointweave",
        description="PointWeave: feed-forward novel-view synthesis from posed photos.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        module = importlib.import_module(f"pipelines.cli.{name.replace('-', '_')}")
        cmd = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(cmd)
        cmd.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    if threading.current_thread() is threading.main_thread():
        # `kill`, a CI timeout or a scheduler's SIGTERM cleans up like Ctrl-C: every job writes
        # to temporary names and removes them on KeyboardInterrupt. Installed before the subcommands
        # are imported: that takes seconds (torch, pycolmap), and a SIGTERM then killed the process
        # with no word (ingest puts this handler back after pycolmap's import replaces it).
        signal.signal(signal.SIGTERM, _terminate)
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
    except KeyboardInterrupt:
        print("pointweave: interrupted while starting; nothing was written", file=sys.stderr)
        return 130
    if not getattr(args, "_run", None):
        parser.print_help()
        return 0
    code = _dispatch(args)
    if argv is None and code == 0 and threading.current_thread() is threading.main_thread():
        # The job is done and its outputs are complete; the interpreter's teardown (torch, pycolmap)
        # takes seconds on a busy machine, and a SIGTERM then reported the finished job as killed (-15).
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    return code


def _dispatch(args: argparse.Namespace) -> int:
    mark = committed_count()
    try:
        return int(args._run(args) or 0)
    except PointWeaveError as err:
        print(f"pointweave {args.command}: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        if err.errno not in _WRITE_ERRORS:
            raise
        where = err.filename or "an output file"
        print(f"pointweave {args.command}: error: {where}: {err.strerror}; free some space or choose another "
              "output location (nothing was left half-written)", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:
        output = getattr(args, "output", None)
        kept = committed_since(mark)  # this job's outputs only, not an earlier job's in the same process
        if args.command in ONE_OUTPUT_COMMANDS and output is not None and Path(output).resolve() in kept:
            # the signal came after the one output was renamed into place (while the report printed)
            print(f"pointweave {args.command}: interrupted after {output} was complete; it is kept", file=sys.stderr)
            return 0
        # The trainer says where it checkpointed; other jobs have removed their partial outputs.
        detail = str(err) or "partial outputs were removed"
        if kept and not str(err):
            # a multi-output job (flythrough: video, sheet, frames) stopped between its outputs
            names = ", ".join(str(p) for p in kept[:4]) + (f" and {len(kept) - 4} more" if len(kept) > 4 else "")
            detail = f"these outputs were complete and are kept: {names}; the unfinished ones were removed"
        print(f"pointweave {args.command}: interrupted; {detail}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
