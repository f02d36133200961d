"""The ``--rrd`` option that ``citrusmap detect``, ``map`` and ``plan`` share: a Rerun recording of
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
    """Refuse, before any work, an ``--rrd`` that names the command's map (``--db``) or plan
    (``-o``) file (the recording would overwrite it), a folder, or a file in a folder that exists
    and cannot be written (the run would be done before the recording failed).

    Raises
    ------
    CitrusmapError
        Naming the option and the file.
    """
    import os
    from pathlib import Path

    from pipeline.errors import CitrusmapError

    if args.rrd is None:
        return
    rrd = Path(args.rrd)
    for opt, what in (("db", "map"), ("output", "plan")):
        other = getattr(args, opt, None)
        if other is not None and rrd.resolve() == Path(other).resolve():
            raise CitrusmapError(f"--rrd {args.rrd}: is the {what} file; the recording needs a file of its own")
    if rrd.is_dir():
        raise CitrusmapError(f"--rrd {args.rrd}: is a folder; name the recording's file, e.g. {rrd / 'map.rrd'}")
    parent = next((q for q in [rrd.resolve().parent, *rrd.resolve().parents] if q.exists()), None)
    if parent is not None and not os.access(parent, os.W_OK):
        raise CitrusmapError(f"--rrd {args.rrd}: cannot write in {parent}")


def open_recording(args, name: str):
    """A :class:`pipeline.rerun_log.RerunLog` writing ``--rrd`` (application id "citrusmap
    ``name``"), or a context that gives None when there is no ``--rrd``.  The command has checked
    the path with :func:`check_recording_path` before its work began."""
    import contextlib

    if args.rrd is None:
        return contextlib.nullcontext(None)
    from pipeline.rerun_log import RerunLog

    return RerunLog(args.rrd, application_id=f"citrusmap {name}", world_up=args.world_up)


def log_perceived_view(log, index: int, view, rig, left, right, result) -> None:
    """One view as perception saw it (``result``: a :class:`pipeline.perceive.ViewResult` with its
    masks), at ``index`` on the recording's ``view`` timeline; ``right`` None for a left-only view."""
    log.set_time(view=index, pick=0)
    log.log_view(view.id, view.world_T_left, rig, left, right, left_mask=result.left_mask,
                 right_mask=result.right_mask, left_detections=result.left_detections,
                 right_detections=result.right_detections, matches=result.matches,
                 observations=result.observations)


def size_text(path) -> str:
    """A file's size as "1.2 MB", for the command's summary line."""
    import os

    try:
        return f"{os.path.getsize(path) / 1e6:.1f} MB"
    except OSError:
        return "size unknown"
