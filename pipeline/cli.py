"""The ``citrusmap`` command: a thin front over the library.

Each subcommand lives in ``pipeline/commands/<name>.py`` with ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args) -> int``.  Command modules import heavy libraries
inside ``run`` so that ``citrusmap --help`` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import os
import re
import sys

from .errors import CitrusmapError

# NumPy's and SciPy's OpenBLAS start a thread per core and keep them spinning between calls.
# The pipeline's matrix products are small (circle hypotheses × contour points), so those threads
# only take cores from OpenCV, GTSAM and the --jobs workers: a 16-view canopy map took 3.9–4.4 s
# with them and 3.2–3.8 s without (docs/benchmarks.md).  Set before anything imports NumPy, and
# inherited by the worker processes; a user's own setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# (subcommand, module) in the order a user meets them.
COMMANDS = [
    ("calibrate", "calibrate"),
    ("calibrate-hand-eye", "hand_eye"),
    ("make-session", "make_session"),
    ("simulate", "simulate"),
    ("train-detector", "train_detector"),
    ("detect", "detect"),
    ("map", "map"),
    ("export", "export"),
    ("pick", "pick"),
    ("plan", "plan"),
    ("evaluate", "evaluate"),
    ("demo", "demo"),
]


class _DefaultsFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Adds '(default: X)' to an option's help unless the help already says its default, or the
    default is nothing worth saying (None, or False for a flag)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default is None or action.default is False:
            return text
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="citrusmap",
        description="3D map of citrus fruit from a stereo rig, and the order and paths to pick them.",
        epilog="Run 'citrusmap COMMAND --help' for a command's options. Units: metres, radians.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module_name in COMMANDS:
        try:
            module = importlib.import_module(f"pipeline.commands.{module_name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"pipeline.commands.{module_name}":
                raise
            continue  # command not built into this installation
        p = sub.add_parser(name, help=module.HELP, description=getattr(module, "DESCRIPTION", module.HELP),
                           formatter_class=_DefaultsFormatter)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


_NEGATIVE_NUMBER_LIST = re.compile(r"^-(\d|\.\d)[^,]*(,[^,]*)+$")


def attach_negative_lists(argv: list[str]) -> list[str]:
    """``['--start', '-0.3,0,1']`` → ``['--start=-0.3,0,1']``.

    argparse reads a value that starts with '-' as an option unless it is one plain negative
    number, so ``--start -0.3,0,1`` (a world point left of the origin) was refused with
    "expected one argument". A comma-separated list of numbers is never an option name, so it is
    joined to the option before it.
    """
    out: list[str] = []
    for token in argv:
        if (out and _NEGATIVE_NUMBER_LIST.match(token) and out[-1].startswith("--") and "=" not in out[-1]
                and out[-1] != "--"):
            out[-1] = f"{out[-1]}={token}"
        else:
            out.append(token)
    return out


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(attach_negative_lists(sys.argv[1:] if argv is None else list(argv)))
    try:
        return int(args._run(args) or 0)
    except CitrusmapError as exc:
        print(f"citrusmap {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader of our output went away (`| head`): not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
        return 141
    except OSError as exc:  # a folder that cannot be made, a file that cannot be written
        where = exc.filename if exc.filename is not None else "file system"
        why = exc.strerror or str(exc)
        if isinstance(exc, FileExistsError):  # mkdir of an output folder that is a file
            why = "exists and is not a folder"
        print(f"citrusmap {args.command}: error: {where}: {why}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"citrusmap {args.command}: interrupted", file=sys.stderr)
        return 130
    except ImportError as exc:
        # Ctrl-C while a compiled module initialises (open3d, imported when first needed)
        # surfaces as "ImportError: initialization failed" raised while handling the interrupt
        if isinstance(exc.__context__, KeyboardInterrupt):
            print(f"citrusmap {args.command}: interrupted", file=sys.stderr)
            return 130
        raise


if __name__ == "__main__":
    sys.exit(main())
