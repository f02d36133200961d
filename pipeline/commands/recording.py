"""The ``--rrd`` option that ``citrusmap map`` and ``citrusmap plan`` share: a Rerun recording of
what the command did, written by :class:`pipeline.rerun_log.RerunLog` (the one module that talks
to Rerun)."""
from __future__ import annotations


def add_recording_arguments(parser, what: str) -> None:
    """``--rrd FILE`` and ``--world-up``: the Rerun recording a command can write (``what`` it holds)."""
    parser.add_argument("--rrd", default=None, metavar="FILE",
                        help=f"also write a Rerun recording of {what} (open it with 'rerun FILE'; "
                             "an existing file is replaced)")
    parser.add_argument("--world-up", default="z", choices=["z", "-y"],
                        help="the world axis the recording shows as up: z (a robot base, the simulator) or -y "
                             "(a world aligned with a camera's optical frame); default z")


def check_recording_path(args) -> None:
    """Refuse an ``--rrd`` that names the command's map (``--db``) or plan (``-o``) file, before
    any work: the recording would overwrite it.

    Raises
    ------
    CitrusmapError
        Naming the option and the file.
    """
    from pathlib import Path

    from pipeline.errors import CitrusmapError

    if args.rrd is None:
        return
    for opt, what in (("db", "map"), ("output", "plan")):
        other = getattr(args, opt, None)
        if other is not None and Path(args.rrd).resolve() == Path(other).resolve():
            raise CitrusmapError(f"--rrd {args.rrd}: is the {what} file; the recording needs a file of its own")


def open_recording(args, name: str):
    """A :class:`pipeline.rerun_log.RerunLog` writing ``--rrd`` (application id "citrusmap
    ``name``"), or a context that gives None when there is no ``--rrd``."""
    import contextlib

    if args.rrd is None:
        return contextlib.nullcontext(None)
    check_recording_path(args)
    from pipeline.rerun_log import RerunLog

    return RerunLog(args.rrd, application_id=f"citrusmap {name}", world_up=args.world_up)


def size_text(path) -> str:
    """A file's size as "1.2 MB", for the command's summary line."""
    import os

    try:
        return f"{os.path.getsize(path) / 1e6:.1f} MB"
    except OSError:
        return "size unknown"
