"""Time opening a large session: ``load_session`` with and without the image-header check.

Usage: python scripts/bench_session.py [N_VIEWS] [--decode]
(default 2000 stereo views, 640×480 PNG/JPEG; --decode also times validate_images)
Prints what it measured and on what machine; asserts nothing.
"""
from __future__ import annotations

import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from pipeline.rig import thesis_rig
from pipeline.session import load_session, validate_images, write_session


def main(n_views: int = 2000, decode: bool = False) -> None:
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "left").mkdir()
        (root / "right").mkdir()
        png = cv2.imencode(".png", image)[1].tobytes()
        jpg = cv2.imencode(".jpg", image)[1].tobytes()
        views = []
        for k in range(n_views):
            ext, data = ("png", png) if k % 2 else ("jpg", jpg)
            for side in ("left", "right"):
                (root / side / f"v{k:05d}.{ext}").write_bytes(data)
            views.append({"id": f"v{k:05d}", "left": f"left/v{k:05d}.{ext}", "right": f"right/v{k:05d}.{ext}",
                          "world_T_left": np.eye(4), "stamp": float(k)})
        write_session(root, thesis_rig(), views)
        os.sync()
        for check in (True, False):
            best = float("inf")
            for _ in range(3):
                t0 = time.perf_counter()
                load_session(root, check_images=check)
                best = min(best, time.perf_counter() - t0)
            print(f"load_session({n_views} stereo views, check_images={check}): {best * 1000:.0f} ms (best of 3)")
        if decode:
            t0 = time.perf_counter()
            validate_images(load_session(root), show_progress=False)
            print(f"validate_images (decodes all {2 * n_views} images): {time.perf_counter() - t0:.1f} s")
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"Python {platform.python_version()}, OpenCV {cv2.__version__}; files in {tempfile.gettempdir()}")


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--decode"]
    main(int(args[0]) if args else 2000, decode="--decode" in sys.argv)
