"""Time the simulator per scenario at full resolution and (with --docs) save one preview PNG each.

Usage: .venv/bin/python scripts/bench_simulate.py [--scenarios canopy exp1 ...] [--docs]
Prints wall and CPU seconds per session and the machine it ran on; nothing is asserted.
"""
from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from pipeline.session import load_session
from pipeline.sim import SCENARIOS, build_scenario, describe, write_scenario

PREVIEW_VIEW = {"exp1": 4, "exp2": 0, "exp3": 0, "exp4": 1, "canopy": 3, "canopy-mono": 3}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenarios", nargs="*", default=list(SCENARIOS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--docs", action="store_true", help="write docs/sim-SCENARIO.png (left|right of one view)")
    args = ap.parse_args()
    print(f"machine: {platform.node()} {platform.machine()}, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}")
    docs = Path(__file__).resolve().parents[1] / "docs"
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.scenarios:
            t0, c0 = time.perf_counter(), time.process_time()
            spec = build_scenario(name, args.seed)
            root = write_scenario(spec, Path(tmp) / name)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            n = len(spec.view_ids)
            print(f"{describe(spec)}\n  wall {wall:.1f} s ({wall / n:.2f} s/view), CPU {cpu:.1f} s; "
                  f"load avg {os.getloadavg()[0]:.2f}")
            if args.docs:
                view = load_session(root).views[PREVIEW_VIEW[name]]
                images = [view.load_left()] + ([view.load_right()] if view.right else [])
                cv2.imwrite(str(docs / f"sim-{name}.png"), np.hstack(images))


if __name__ == "__main__":
    main()
