"""Progress bars for anything that takes more than a second (tqdm, on stderr).

Quiet when stderr is not a terminal and CITRUSMAP_PROGRESS is not set, so logs and tests
stay clean; set CITRUSMAP_PROGRESS=1 to force bars, 0 to hide them.
"""
from __future__ import annotations

import os
import sys

from tqdm import tqdm


def progress(iterable=None, desc: str = "", total: int | None = None, **kwargs):
    """Wrap an iterable (or make a manual bar when ``iterable`` is None) with a tqdm bar."""
    flag = os.environ.get("CITRUSMAP_PROGRESS")
    disable = (flag == "0") or (flag is None and not sys.stderr.isatty())
    return tqdm(iterable, desc=desc, total=total, disable=disable, leave=False, dynamic_ncols=True, **kwargs)
