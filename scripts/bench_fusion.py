"""Benchmark fusion: time per ISAM2 view update and per whole ingest for maps of 100 and 1000 fruits.

Usage::

    .venv/bin/python scripts/bench_fusion.py [--sizes 100,1000] [--write docs/benchmarks.md]
        [--python-memory] [--relinearize-threshold T] [--relinearize-skip N] [--extra-iterations N]
        [--factorization CHOLESKY|QR] [--wildfire-threshold T]

Synthetic stereo observations (fusion.synthetic) of a canopy wall scanned by a row of views,
twice: the first pass builds the map, the second re-visits it, and the second pass's views are
timed (the map then holds all N fruits).  Peak memory: ``ru_maxrss`` (whole process, includes
GTSAM's C++ heap); with ``--python-memory`` also ``tracemalloc`` (Python allocations — it slows
Python code, so the times are then pessimistic).
"""
from __future__ import annotations

import argparse
import os
import platform
import re
import resource
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fusion.graph import GraphConfig  # noqa: E402
from fusion.mapper import Mapper, MapperConfig  # noqa: E402
from fusion.store import MapStore  # noqa: E402
from fusion.synthetic import perturb_pose, random_canopy, score_map, synthetic_observations  # noqa: E402
from pipeline.frames import look_at  # noqa: E402
from pipeline.rig import thesis_rig  # noqa: E402
from pipeline.session import PoseSigma, View  # noqa: E402


def scan_views(width: float, n_views: int, rng, sigma: PoseSigma, distance: float = 0.9, passes: int = 2):
    out = []
    for p in range(passes):
        for k, x in enumerate(np.linspace(-width / 2, width / 2, n_views)):
            for z in (0.75, 1.25):
                eye = np.array([x + rng.normal(0, 0.02), -distance, z + rng.normal(0, 0.02)])
                true = look_at(eye, eye + np.array([rng.normal(0, 0.05), distance, rng.normal(0, 0.05)]))
                view = View(f"p{p}x{k:03d}z{z:.2f}", None, None, perturb_pose(true, sigma, rng), sigma)
                out.append((view, true))
    return out


def bench(n_fruits: int, seed: int = 0, graph: GraphConfig | None = None, python_memory: bool = False) -> dict:
    rng = np.random.default_rng(seed)
    rig = thesis_rig()
    width = 0.6 * n_fruits / 100  # keeps the density (and fruits per view) the same
    centres = random_canopy(n_fruits, rng, center=(0.0, 0.0, 1.0), extent=(width, 0.4, 0.9))
    sigma = PoseSigma(0.003, np.radians(0.1))
    views = scan_views(width, max(4, int(round(width / 0.12))), rng, sigma)
    if python_memory:
        tracemalloc.start()
    with tempfile.TemporaryDirectory() as tmp, MapStore(Path(tmp) / "bench.sqlite") as store:
        mapper = Mapper(store, rig, MapperConfig(graph=graph or GraphConfig()))
        rows = []
        for i, (view, true) in enumerate(views):
            obs, _ = synthetic_observations(view, true, centres, rig, np.random.default_rng([seed, i]))
            r = mapper.ingest(view, obs)
            rows.append((view.id.startswith("p1"), r.update_seconds, r.seconds, r.n_observations, len(mapper.fruits)))
        fruits = store.fruits()
        t0 = time.perf_counter()
        Mapper(store, config=MapperConfig(graph=graph or GraphConfig()))  # reopen cost: replay of every stored view
        reopen = time.perf_counter() - t0
    py_peak = float("nan")
    if python_memory:
        _, py_peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    timed = [r for r in rows if r[0]]
    upd = np.array([r[1] for r in timed]) * 1000
    ing = np.array([r[2] for r in timed]) * 1000
    s = score_map(fruits, centres)
    return {"n_fruits": n_fruits, "map_fruits": len(fruits), "views": len(views), "timed_views": len(timed),
            "obs_per_view": float(np.mean([r[3] for r in timed])), "update_ms_mean": float(upd.mean()),
            "update_ms_p95": float(np.percentile(upd, 95)), "ingest_ms_mean": float(ing.mean()),
            "ingest_ms_p95": float(np.percentile(ing, 95)), "reopen_s": reopen, "rms_mm": 1000 * s["rms"],
            "py_peak_mb": py_peak / 2 ** 20,
            "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    from importlib.metadata import version
    return (f"{cpu}, {os.cpu_count()} logical cores (shared with other jobs), Python {platform.python_version()}, "
            f"{platform.system()} {platform.release()}, GTSAM {version('gtsam')}, NumPy {np.__version__}")


def markdown(results: list[dict], graph: GraphConfig) -> str:
    lines = ["## Fusion", "",
             f"`scripts/bench_fusion.py` on {machine()}; measured {time.strftime('%Y-%m-%d')}. Synthetic stereo "
             "observations of a canopy wall scanned twice by a row of views (pose σ 3 mm / 0.1°); the second "
             "pass is timed, when the map holds every fruit. *update* is the ISAM2 update of one view "
             "(`FruitGraph.update`); *ingest* is the whole `Mapper.ingest` (association, update, marginals of "
             "touched fruits, one SQLite transaction). Goals: update ≤ 20 ms at 100 fruits, ≤ 100 ms at 1000. "
             f"ISAM2: {graph.factorization}, relinearize threshold {graph.relinearize_threshold:g} / skip "
             f"{graph.relinearize_skip}, wildfire {graph.wildfire_threshold:g}, up to {graph.extra_iterations} "
             "extra iterations per view.", "",
             "| fruits | views | obs/view | update mean (p95) ms | ingest mean (p95) ms | reopen (replay) s | "
             "RMS error mm | Python peak MB | max RSS MB |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        lines.append(f"| {r['n_fruits']} | {r['views']} | {r['obs_per_view']:.0f} | {r['update_ms_mean']:.1f} "
                     f"({r['update_ms_p95']:.1f}) | {r['ingest_ms_mean']:.1f} ({r['ingest_ms_p95']:.1f}) | "
                     f"{r['reopen_s']:.2f} | {r['rms_mm']:.2f} | "
                     f"{'–' if np.isnan(r['py_peak_mb']) else format(r['py_peak_mb'], '.1f')} | {r['maxrss_mb']:.0f} |")
    lines.append("")
    lines.append("max RSS is the whole process after all sizes ran (includes GTSAM's heap and imported libraries); "
                 "Python peak (tracemalloc) only with `--python-memory`, which slows Python code. Times vary "
                 "about 2× with the load other jobs put on the 2 shared cores (same config at 1000 fruits: "
                 "update mean 21–37 ms, p95 36–77 ms in three runs).")
    return "\n".join(lines) + "\n"


def write_section(path: Path, section: str) -> None:
    text = path.read_text() if path.exists() else "# Benchmarks\n\n"
    pattern = re.compile(r"^## Fusion\n.*?(?=^## |\Z)", re.S | re.M)
    text = pattern.sub(section + "\n", text) if pattern.search(text) else text.rstrip("\n") + "\n\n" + section
    path.write_text(text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="100,1000")
    ap.add_argument("--write", type=Path, default=None, help="update the '## Fusion' section of this file")
    ap.add_argument("--python-memory", action="store_true", help="also trace Python allocations (slower)")
    d = GraphConfig()
    ap.add_argument("--relinearize-threshold", type=float, default=d.relinearize_threshold)
    ap.add_argument("--relinearize-skip", type=int, default=d.relinearize_skip)
    ap.add_argument("--wildfire-threshold", type=float, default=d.wildfire_threshold)
    ap.add_argument("--extra-iterations", type=int, default=d.extra_iterations)
    ap.add_argument("--factorization", default=d.factorization, choices=("CHOLESKY", "QR"))
    args = ap.parse_args(argv)
    graph = GraphConfig(relinearize_threshold=args.relinearize_threshold, relinearize_skip=args.relinearize_skip,
                        wildfire_threshold=args.wildfire_threshold, extra_iterations=args.extra_iterations,
                        factorization=args.factorization)
    results = []
    for n in (int(s) for s in args.sizes.split(",")):
        r = bench(n, graph=graph, python_memory=args.python_memory)
        print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in r.items()), flush=True)
        results.append(r)
    section = markdown(results, graph)
    print(section)
    if args.write:
        write_section(args.write, section)
    return 0


if __name__ == "__main__":
    sys.exit(main())
