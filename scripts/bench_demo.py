"""Time ``citrusmap demo`` (defaults, seed 7) into a fresh folder and print what was measured.

    .venv/bin/python scripts/bench_demo.py [--out /tmp/bench-demo] [--seed 7]

Prints the wall time, the time per phase, the outcome counts and the machine (cores, load).
"""
from __future__ import annotations

import argparse
import os
import platform
import tempfile


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None)
    ap.add_argument("--seed", type=int, default=7)
    a = ap.parse_args()
    from pipeline.demo import run_demo

    out = a.out or tempfile.mkdtemp(prefix="bench-demo-")
    load0 = os.getloadavg()
    r = run_demo(out, a.seed, mode="fresh", echo=lambda *_: None)
    load1 = os.getloadavg()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load average {load0[0]:.1f} at start, {load1[0]:.1f} at the end")
    print(f"demo seed {a.seed}: {r.seconds:.1f} s wall, {r.n_views} stereo views, recording {r.rrd_bytes / 1e6:.2f} MB")
    print("phases (s): " + ", ".join(f"{k} {v:.1f}" for k, v in r.phase_seconds.items()))
    print(f"picked {len(r.picked)}, lost {len(r.lost)}, unreachable {len(r.unreachable)}, "
          f"left on the tree {len(r.left_on_tree)} (never confirmed {len(r.missed)}), reappeared {len(r.reappeared)}, "
          f"depth error {r.summary.get('depth_error_pct', float('nan')):.3f} %")
    print(f"output: {out}")


if __name__ == "__main__":
    main()
