#!/usr/bin/env python
"""Run ``citrusmap demo`` on many seeds and print what the picking loop did on each.

This is the check a change to perception or fusion has to pass before it becomes a default: on
every seed, every fruit picked, none unreachable that was reachable before, no picked fruit back
in the map (docs/demo.md). Each seed runs in a fresh process (OMPL takes one global seed per
process, so a second demo in the same process would not repeat a lone run), ``--jobs`` at a time,
into ``OUT/seed-N`` (fresh each time).

Printed per seed and in total: fruit picked of the true fruit, fruit left on the tree, places the
arm found empty and how many of those were *last tries* (candidates seen once and never confirmed,
tried at the end), last tries that did find a fruit, map fruit reported unreachable, picked fruit
that came back in the map, the depth error after the scan, and the wall time.

Usage::

    .venv/bin/python scripts/eval_demo.py [--seeds 1-16] [--jobs 2] [--out /tmp/eval-demo]
"""
from __future__ import annotations

import argparse
import multiprocessing
import os
import platform
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from perception_eval import seeds_arg  # noqa: E402


def run_one(seed: int, out: str) -> dict:
    """One fresh demo run; its outcome as plain values."""
    from pipeline.demo import run_demo

    r = run_demo(out, seed, mode="fresh", echo=lambda *_: None)
    tried = set(r.tried)
    return {"seed": seed, "true": r.n_true, "picked": len(r.picked), "left": len(r.left_on_tree),
            "empty": len(r.lost), "empty_last_try": len(tried & set(r.lost)),
            "last_try_found": len(tried & set(r.picked)), "unreachable": len(r.unreachable),
            "reappeared": len(r.reappeared), "depth_pct": r.summary.get("depth_error_pct", float("nan")),
            "seconds": r.seconds, "status": r.status}


def table(rows: list[dict]) -> str:
    """Markdown table of the runs and their totals."""
    lines = ["| seed | picked | left on the tree | found empty (last tries) | last tries that found a fruit "
             "| unreachable | picked fruit back | depth error after the scan % | wall s |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        status = "" if r["status"] == "done" else f" ({r['status']})"
        lines.append(f"| {r['seed']} | {r['picked']} / {r['true']}{status} | {r['left']} | {r['empty']} ({r['empty_last_try']}) "
                     f"| {r['last_try_found']} | {r['unreachable']} | {r['reappeared']} | {r['depth_pct']:.3f} "
                     f"| {r['seconds']:.0f} |")

    def total(key):
        return sum(r[key] for r in rows)

    lines.append(f"| all {len(rows)} | **{total('picked')} / {total('true')}** | {total('left')} "
                 f"| {total('empty')} ({total('empty_last_try')}) | {total('last_try_found')} | {total('unreachable')} "
                 f"| {total('reappeared')} | | {total('seconds'):.0f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=seeds_arg, default=seeds_arg("1-16"), help="e.g. 1-16 or 1,3,5")
    ap.add_argument("--jobs", type=int, default=2, help="demo runs at a time (one process each)")
    ap.add_argument("--out", default=None, help="folder for the runs (default: a new temporary one)")
    args = ap.parse_args(argv)
    if args.jobs < 1:
        ap.error(f"--jobs {args.jobs}: must be at least 1")
    out = Path(args.out or tempfile.mkdtemp(prefix="eval-demo-"))
    out.mkdir(parents=True, exist_ok=True)
    load0, t0 = os.getloadavg(), time.perf_counter()
    # a fresh interpreter per run (spawn, one task per child): see the module docstring
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=multiprocessing.get_context("spawn"),
                             max_tasks_per_child=1) as pool:
        futures = [pool.submit(run_one, s, str(out / f"seed-{s}")) for s in args.seeds]
        rows = [f.result() for f in futures]
    load1 = os.getloadavg()
    print(table(rows))
    print()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, {args.jobs} runs at a "
          f"time, load average {load0[0]:.1f} at start and {load1[0]:.1f} at the end; "
          f"{time.perf_counter() - t0:.0f} s in all; runs in {out}")
    bad = [r["seed"] for r in rows if r["left"] or r["reappeared"] or r["status"] != "done"]
    print("every fruit picked, none came back" if not bad else f"seeds that left fruit or got a picked one back: {bad}")
    return 0 if not bad else 1


if __name__ == "__main__":
    sys.exit(main())
