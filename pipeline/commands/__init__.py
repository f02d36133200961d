"""One module per ``citrusmap`` subcommand (see :mod:`pipeline.cli`)."""
from __future__ import annotations


def _finite_number(unit: str, allow_zero: bool):
    import argparse
    import math

    suffix = f" ({unit})" if unit else ""
    bound = "≥ 0" if allow_zero else "> 0"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"'{text}' is not a number{suffix}") from None
        if not (math.isfinite(value) and (value >= 0 if allow_zero else value > 0)):
            raise argparse.ArgumentTypeError(f"{text} is not a finite number {bound}{suffix}")
        return value
    return parse


def positive_number(unit: str = ""):
    """An argparse ``type`` for a finite number > 0 (``unit`` names it in the error): a zero,
    negative or NaN scale or distance would make the command do nothing, silently, or fail deep
    inside OpenCV."""
    return _finite_number(unit, allow_zero=False)


def non_negative_number(unit: str = ""):
    """An argparse ``type`` for a finite number ≥ 0 (a margin may be zero)."""
    return _finite_number(unit, allow_zero=True)


def worker_count(text: str) -> int:
    """An argparse ``type`` for ``--jobs``: a whole number ≥ 0 of worker processes, 0 meaning one
    per core."""
    import argparse
    import os

    try:
        n = int(text)
    except ValueError:
        n = -1
    if n < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a whole number of worker processes (0: one per core)")
    return n or os.cpu_count() or 1


def add_jobs_argument(parser, what: str) -> None:
    """``--jobs N``: perceive the views in N worker processes (:func:`pipeline.perceive.perceive_views`)."""
    parser.add_argument("--jobs", type=worker_count, default=1, metavar="N",
                        help=f"perceive the views in N worker processes, {what}; 0: one per core")


def positive_integer(text: str) -> int:
    """An argparse ``type`` for a whole number > 0."""
    import argparse

    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a whole number") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text} is not a whole number > 0")
    return value


def number_list(count: int, what: str):
    """An argparse ``type`` for ``count`` comma-separated finite numbers (``what`` names them in
    the error, e.g. ``"T,R (metres, radians)"``)."""
    def parse(text: str) -> list[float]:
        import argparse
        import math

        try:
            values = [float(x) for x in text.split(",")]
        except ValueError:
            values = []
        if len(values) != count or not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"'{text}': expected {count} comma-separated numbers {what}")
        return values
    return parse


def open_session(args):
    """``load_session(args.session)``: its warnings (misspelt-looking keys) on standard error, and
    the fruit size and distance it gives, which perception then takes (:func:`pipeline.perceive.for_session`)."""
    import sys

    from pipeline.session import load_session

    session = load_session(args.session)
    for warning in session.warnings:
        print(f"citrusmap {args.command}: warning: {warning}", file=sys.stderr)
    if session.fruit is not None:
        sigma = "" if session.fruit.size_sigma is None else f", spread σ {session.fruit.size_sigma:.4f} m"
        print(f"fruit size from {session.root / 'session.yaml'}: semi-axes "
              + ", ".join(f"{x:.4f}" for x in session.fruit.semi_axes) + f" m{sigma}")
    if session.working_distance is not None:
        near, far = session.working_distance
        print(f"fruit distance from {session.root / 'session.yaml'}: {near:g}–{far:g} m from the camera")
    return session


def fruit_size(text: str) -> tuple[float, float]:
    """An argparse ``type`` for ``A,C``: the fruit's equatorial and polar semi-axes, metres."""
    import argparse
    import math

    from pipeline.session import FRUIT_SEMI_AXIS_RANGE_M

    try:
        a, c = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}': expected two comma-separated semi-axes A,C in metres, "
                                         f"e.g. 0.030,0.027") from None
    lo, hi = FRUIT_SEMI_AXIS_RANGE_M
    if not all(math.isfinite(x) and lo <= x <= hi for x in (a, c)):
        raise argparse.ArgumentTypeError(f"'{text}': semi-axes must be {lo:g}-{hi:g} m (metres, not millimetres)")
    return a, c
