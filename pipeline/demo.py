"""The whole loop in simulation: scan a canopy, fuse the map, plan, pick fruit by fruit, re-map.

:func:`run_demo` is what ``citrusmap demo`` runs.  Steps:

1. simulate a stereo scan of a canopy into ``OUT/session`` (``pipeline.sim``);
2. perceive every view and ingest it into the map ``OUT/map.sqlite`` (``fusion.Mapper``);
3. build the canopy obstacle cloud (dense stereo) and plan the picking order and paths
   (``planning``), written to ``OUT/plan.json``;
4. picking loop: take the plan's next fruit, mark it picked in the map, remove it from the
   simulated scene and move its neighbours 1–3 cm (branches spring back), render a view of
   the spot from the side the rig saw it from, append that view to the session, perceive and
   ingest it, replan — until no planned fruit is left; then two views aimed at each map fruit
   seen in one view only (confirmed if it is really there, then picked), and a sweep of a few
   views over the whole tree (fruit hidden behind picked ones come into sight); picking goes
   on while a sweep brings new fruit (at most ``max_sweeps``); last, one approach to each map
   fruit seen in one view only that nothing confirmed (``try_unconfirmed``);
5. ``OUT/report.md``: the map's evaluation after the scan (thesis-style tables), the picking
   loop's record (true fruit left on the tree that were never confirmed are reported as
   failures), the recording's size and the wall time per phase.

The simulator, the displacements and the views are seeded, and the planner's roadmap has a
fixed size instead of a time budget; the picking order of more than 18 fruit comes from
fast-tsp's time-budgeted, randomly seeded search, so on a loaded machine two runs of one seed
can part (docs/demo.md).  A view that fusion cannot take is logged and skipped (the store's
transaction keeps the map intact).

The steps themselves are :class:`pipeline.demo_run.DemoRun`'s methods; this module holds the
configuration, the result, the manifest and the report.

Everything is logged to ``OUT/demo.rrd`` (:mod:`pipeline.rerun_log`).  ``OUT/run.json`` is the
run manifest (seed, configuration, steps done): a second run into the same folder continues
the same run or refuses a different one, so two runs are never mixed.
"""
from __future__ import annotations

import dataclasses
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from .errors import CitrusmapError

MANIFEST = "run.json"
MANIFEST_VERSION = 1
#: What the demo writes into its folder (``--fresh`` removes exactly these).
OUTPUTS = ("session", "map.sqlite", "map.sqlite-wal", "map.sqlite-shm", "plan.json", "demo.rrd", "report.md",
           MANIFEST, "report-error-vs-distance.png", "report-estimated-vs-actual.png", "report-top-view.png")
DEFAULT_SEED = 7
VERIFY_PREFIX = "c"  # view ids of the close views that verify tentative fruit (scan: v…, picks: p…, sweeps: s…)


class DemoError(CitrusmapError):
    """The output folder holds another run, or a step of the demo cannot go on."""


@dataclass
class DemoConfig:
    """The demo's embedded defaults (all SI units).

    scenario : simulator scenario of the scan.
    n_fruits, n_views : scenario size (None: the scenario's default).
    scale : image scale of the simulated rig (1 = 640×480).
    method : perception method (see ``pipeline.perceive.METHODS``).
    dense : dense-stereo estimates for left detections without a stereo match
        (``PerceptionConfig.dense``, :mod:`pipeline.dense`), as ``citrusmap map`` makes them.
    neighbour_radius_m : fruit within this distance of a picked one move when it is picked …
    displacement_m : … by a random offset of this length range (metres).
    view_distance_m : distance of the verification viewpoint from the picked fruit (None: that of
        the nearest scan view).
    ee_radius_m : end-effector radius for the planner.
    max_sweeps, sweep_views, sweep_shift_m : when no planned fruit is left, up to ``max_sweeps``
        sweeps of ``sweep_views`` views each (scan viewpoints moved ``sweep_shift_m`` sideways)
        look at the whole tree again; picking goes on while a sweep brings new fruit.
    verify_tentative, verify_views, verify_shift_m : when the plan is done, look at each map fruit
        seen in one view only (tentative, or lost by fusion after missed predictions) from close
        by: ``verify_views`` views aimed at it, ``verify_shift_m`` to either side, so a real fruit
        gets confirmed and picked.
    try_unconfirmed : before leaving the tree, the arm tries once each map fruit that was never
        confirmed (under fusion's counting rule: seen in one view only) and that the close views
        could not confirm (not one the robot found empty, and not within ``try_clear_radii`` of its
        radius of a picked one's centre).  An approach costs seconds; a fruit left on the tree
        costs the fruit (one mostly hidden behind leaves is seen well once, if ever).
    try_clear_radii : a candidate this close to a picked fruit (in its own radii) is that fruit,
        seen before it was picked, and gets no try.  Touching fruit have their centres about two
        radii apart, so 2 left out the neighbour of a picked fruit (demo seed 9: f02, 1.92 radii
        from its picked neighbour f03); the picked fruit's own leftovers lay within 1.5 radii in
        18 of 22 cases over seeds 1–16 (docs/demo.md).
    roadmap_milestones : size of the planner's roadmap; a fixed size rather than a time budget
        keeps a seed's run the same on a loaded machine.
    replan_move_m : the planner sees a fruit's new fused position only once it moved this far.
    detector : detector model name or path (None: the model trained on the simulator's renders).
    max_steps_factor : safety stop after this many steps per initial map fruit.
    jpeg_quality : quality of the images in the recording.
    """

    scenario: str = "canopy"
    n_fruits: int | None = None
    n_views: int | None = None
    scale: float = 1.0
    method: str = "best"  # stereo where a fruit is matched in both images, else statistical (as `citrusmap map`)
    dense: bool = True  # … or first the dense stereo depth of its pixels (pipeline.dense)
    neighbour_radius_m: float = 0.15
    displacement_m: tuple[float, float] = (0.01, 0.03)
    view_distance_m: float | None = None
    ee_radius_m: float = 0.03
    max_steps_factor: float = 4.0
    jpeg_quality: int = 75
    canopy_voxel_m: float = 0.01
    detector: str | None = None  # detector model name or path (None: the simulator's model)
    replan_move_m: float = 0.005  # a fruit moving less than this keeps its planned approach
    plan_statuses: tuple[str, ...] = ("confirmed",)  # which map fruit the robot reaches for
    max_sweeps: int = 2  # whole-tree sweeps when the plan is done (fruit hidden before come into view)
    sweep_views: int = 6  # views per sweep, spread over the scan
    sweep_shift_m: float = 0.12  # sweep viewpoints sit this far beside the scan's (alternating sides)
    verify_tentative: bool = True  # close views of each tentative fruit when the plan is done
    verify_views: int = 2  # close views per tentative fruit …
    verify_shift_m: float = 0.03  # … this far to either side of the one centred on it
    try_unconfirmed: bool = True  # before leaving, one approach to each candidate nothing confirmed
    try_clear_radii: float = 1.5  # … except within this many of its radii of a picked fruit
    roadmap_milestones: int | None = 500  # planner roadmap size (None: PlannerConfig's time budget)

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["displacement_m"] = list(self.displacement_m)
        d["plan_statuses"] = list(self.plan_statuses)
        return d


@dataclass
class DemoResult:
    """What :func:`run_demo` did (figures are measured, not targets)."""

    out_dir: Path
    seconds: float
    n_true: int
    picked: list[str] = field(default_factory=list)          # map ids picked (real fruit)
    lost: list[str] = field(default_factory=list)            # map ids with no fruit there
    unreachable: dict = field(default_factory=dict)          # map id -> reason
    reappeared: list[str] = field(default_factory=list)      # map fruit an emptied place gave rise to (final map)
    unconfirmed: list[str] = field(default_factory=list)     # tentative map fruit never reached for
    tried: list[str] = field(default_factory=list)           # unconfirmed candidates the arm tried at the end
    skipped_views: list[str] = field(default_factory=list)   # views fusion could not take
    n_views: int = 0                                         # views in the session at the end
    phase_seconds: dict = field(default_factory=dict)        # wall time per phase
    left_on_tree: list[str] = field(default_factory=list)    # true fruit never picked
    missed: list[str] = field(default_factory=list)          # … of them, not reported unreachable
    summary: dict = field(default_factory=dict)              # evaluation after the scan
    rrd_bytes: int = 0
    status: str = "done"


# --------------------------------------------------------------------------- manifest
def _manifest(seed: int, config: DemoConfig) -> dict:
    return {"format": f"citrusmap-demo/{MANIFEST_VERSION}", "seed": int(seed), "config": config.as_dict(),
            "status": "running", "stage": "start", "steps": []}


def _write_manifest(out: Path, m: dict) -> None:
    tmp = out / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(m, indent=1))
    tmp.replace(out / MANIFEST)  # atomic: a killed run leaves the old or the new manifest


def prepare_output(out: Path, seed: int, config: DemoConfig, mode: str = "auto") -> dict:
    """Decide what to do with ``out`` and return the manifest to work with.

    ``mode``: 'auto' continues a matching run and refuses a different one; 'fresh' deletes the
    demo's outputs in ``out`` first; 'continue' requires a run to continue.

    Raises
    ------
    DemoError
        When ``out`` holds another run (different seed or configuration), files of an unknown
        run, or nothing to continue.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DemoError(f"{out}: exists and is not a folder")
    path = out / MANIFEST
    if mode == "fresh":
        for name in OUTPUTS:
            p = out / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    wanted = _manifest(seed, config)
    if path.is_file():
        try:
            have = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise DemoError(f"{path}: unreadable run manifest ({exc}); delete {out} or pass --fresh") from None
        differs = [k for k in ("format", "seed", "config") if have.get(k) != wanted[k]]
        if differs:
            detail = "; ".join(f"{k}: folder has {have.get(k)!r}, asked for {wanted[k]!r}" for k in differs
                               if k != "config")
            if "config" in differs:
                keys = sorted(k for k in wanted["config"] if (have.get("config") or {}).get(k) != wanted["config"][k])
                detail = (detail + "; " if detail else "") + f"configuration differs in {', '.join(keys)}"
            raise DemoError(f"{out}: holds another demo run ({detail}); pass --fresh to replace it, "
                            f"or choose another --out")
        return have
    if mode == "continue":
        raise DemoError(f"{path}: no run to continue; run without --continue to start one")
    leftovers = [name for name in OUTPUTS if (out / name).exists()]
    if leftovers:
        raise DemoError(f"{out}: holds demo outputs ({', '.join(leftovers)}) but no {MANIFEST}, so they may "
                        f"belong to another run; pass --fresh to replace them, or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    _write_manifest(out, wanted)
    return wanted


# --------------------------------------------------------------------------- the run
def run_demo(out_dir: str | Path = "out", seed: int = DEFAULT_SEED, config: DemoConfig | None = None, *,
             mode: str = "auto", spawn: bool = False, serve_web: bool = False, echo=print) -> DemoResult:
    """Run (or continue) the demo into ``out_dir``; see the module docstring.

    Parameters
    ----------
    out_dir : output folder.
    seed : simulator seed (also seeds the neighbour displacements and the picking views).
    config : :class:`DemoConfig` (defaults when None).
    mode : 'auto', 'fresh' or 'continue' (see :func:`prepare_output`).
    spawn, serve_web : also stream to a native viewer / serve the web viewer.
    echo : where progress lines go.
    """
    from fusion.store import MapStore

    from .demo_run import DemoRun
    from .rerun_log import RerunLog

    t0 = time.perf_counter()
    config = config or DemoConfig()
    out = Path(out_dir)
    manifest = prepare_output(out, seed, config, mode)
    if manifest.get("status") == "done":
        echo(f"{out}: this demo run (seed {seed}) is already complete; see {out / 'report.md'} "
             f"(pass --fresh to run it again)")
        return DemoResult(out, 0.0, 0, status="already complete")
    run = DemoRun(out, seed, config, manifest, echo)
    run.simulate_scan()
    log = RerunLog(out / "demo.rrd", recording_id=f"citrusmap-demo-{seed}", spawn=spawn, serve_web=serve_web,
                   jpeg_quality=config.jpeg_quality)
    for msg in log.messages:
        echo(msg)
    try:
        with MapStore(out / "map.sqlite") as store:
            run.open(store, log)
            run.map_scan()
            order, skipped = run.first_plan()
            echo(f"plan: {len(order)} fruit in order, {len(skipped)} unreachable")
            run.pick_until_done()
            final_fruits = run.finish()
    finally:
        log.close()
    result = run.result
    result.rrd_bytes = (out / "demo.rrd").stat().st_size if (out / "demo.rrd").exists() else 0
    with run.phases("report"):
        result.seconds = time.perf_counter() - t0
        result.phase_seconds = run.phases.seconds
        write_demo_report(out, result, run.ev, run.truth0, run.scan_fruits, manifest, config, seed, final_fruits,
                          run.continuing)
    result.seconds = time.perf_counter() - t0
    echo(f"done in {result.seconds:.0f} s: picked {len(result.picked)}, unreachable {len(result.unreachable)}, "
         f"lost {len(result.lost)}, left on the tree {len(result.left_on_tree)}; recording "
         f"{result.rrd_bytes / 1e6:.1f} MB; report {out / 'report.md'}")
    return result


def write_demo_report(out: Path, result: DemoResult, ev, truth0, scan_fruits, manifest, config, seed,
                      final_fruits, continuing: bool) -> Path:
    """``OUT/report.md`` (+ the report's PNGs): scan evaluation, picking record, sizes, time."""
    from .evaluate import report_markdown, write_plots

    plots = write_plots(ev, out, prefix="report-", truth=truth0,
                        fruits=[f for f in scan_fruits if f.status in ("confirmed", "tentative", "picked")])
    n_sweeps = sum(st.get("action") == "sweep" for st in manifest["steps"])
    n_verify = sum(st.get("action") == "verify" for st in manifest["steps"])
    tries = [st for st in manifest["steps"] if st.get("last_try")]
    lines = [f"# citrusmap demo report (seed {seed})", "",
             f"Scenario `{config.scenario}`; wall time **{result.seconds:.0f} s**"
             + (" (this invocation; the run was continued)" if continuing else "")
             + f"; {result.n_views} stereo views; recording `demo.rrd` **{result.rrd_bytes / 1e6:.2f} MB**.", "",
             "## Picking loop", "",
             "| quantity | value |", "|---|---|",
             f"| true fruit on the tree | {result.n_true} |",
             f"| steps | {len(manifest['steps'])} (of which {n_sweeps} whole-tree sweeps, {n_verify} "
             f"verification steps of tentative fruit) |",
             f"| picked (a real fruit was there) | {len(result.picked)} |",
             f"| map fruit with no fruit there (marked lost) | {len(result.lost)} |",
             f"| last tries of candidates seen once, never confirmed (a fruit was there / empty) | "
             f"{len(tries)} ({sum(bool(st.get('truth_id')) for st in tries)} / "
             f"{sum(not st.get('truth_id') for st in tries)}) |",
             f"| reported unreachable (map fruit) | {len(result.unreachable)} |",
             f"| tentative map fruit left (seen in one view only, not confirmed by a close view) | "
             f"{len(result.unconfirmed)} |",
             f"| true fruit left on the tree | {len(result.left_on_tree)} |",
             f"| … of which reported unreachable | {len(result.left_on_tree) - len(result.missed)} |",
             f"| … **never confirmed in the map (failures)** | {len(result.missed)} |",
             f"| picked fruit that reappeared in the map | {len(result.reappeared)} |",
             f"| views fusion could not take (skipped) | {len(result.skipped_views)} |",
             f"| map fruit still live at the end | {sum(f.status in ('confirmed', 'tentative') for f in final_fruits)} |",
             ""]
    if result.unreachable:
        lines += ["Unreachable: " + ", ".join(f"{k} ({v})" for k, v in sorted(result.unreachable.items())), ""]
    if result.missed:
        lines += ["True fruit never confirmed in the map, so never reached for (failures): "
                  + ", ".join(result.missed), ""]
    if result.skipped_views:
        lines += ["Views skipped because fusion failed on them: " + ", ".join(result.skipped_views), ""]
    if result.phase_seconds:
        lines += ["Wall time by phase (s): " + ", ".join(f"{k} {v:.1f}" for k, v in result.phase_seconds.items()),
                  ""]
    lines += ["| step | action | map fruit | true fruit | neighbours moved |", "|---|---|---|---|---|"]
    for st in manifest["steps"]:
        if st.get("action") == "sweep":
            lines.append(f"| {st['step']} | sweep | {len(st.get('views') or [])} views | | |")
            continue
        if st.get("action") == "verify":
            lines.append(f"| {st['step']} | verify | {', '.join(st.get('verified') or [])} "
                         f"({len(st.get('views') or [])} close views) | | |")
            continue
        action = st.get("action", "pick") + (" (last try)" if st.get("last_try") else "")
        lines.append(f"| {st['step']} | {action} | {st['map_id']} | "
                     f"{st['truth_id'] or '— (nothing there: marked lost)'} | "
                     f"{len(st.get('moved') or {})} |")
    body = report_markdown(ev, title="Map after the scan (before picking)", plots=plots)
    lines += ["", body.replace("# Map after the scan", "## Map after the scan", 1)]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
