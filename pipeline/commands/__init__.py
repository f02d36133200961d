"""One module per ``citrusmap`` subcommand (see :mod:`pipeline.cli`)."""
from __future__ import annotations


def positive_number(unit: str = ""):
    """An argparse ``type`` for a finite number > 0 (``unit`` names it in the error): a zero,
    negative or NaN scale or distance would make the command do nothing, silently, or fail deep
    inside OpenCV."""
    import argparse
    import math

    suffix = f" ({unit})" if unit else ""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"'{text}' is not a number{suffix}") from None
        if not (value > 0 and math.isfinite(value)):
            raise argparse.ArgumentTypeError(f"{text} is not a finite number > 0{suffix}")
        return value
    return parse
