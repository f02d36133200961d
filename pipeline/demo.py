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

Everything is logged to ``OUT/demo.rrd`` (:mod:`pipeline.rerun_log`; a continued run records
into ``OUT/demo-2.rrd`` …).  ``OUT/run.json`` is the run manifest (seed, configuration, the map
after the scan, steps done): a second run into the same folder continues the same run or
refuses a different one, so two runs are never mixed.
"""
from __future__ import annotations

import dataclasses
import json
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from .errors import CitrusmapError

MANIFEST = "run.json"
MANIFEST_VERSION = 1
RECORDING = "demo.rrd"
#: Recording segments of a continued run: demo-2.rrd, demo-3.rrd … (one per continuing invocation).
SEGMENT = re.compile(r"demo-([0-9]+)\.rrd")
#: What the demo writes into its folder (``--fresh`` removes exactly these, and the segments).
OUTPUTS = ("session", "map.sqlite", "map.sqlite-wal", "map.sqlite-shm", "plan.json", RECORDING, "report.md",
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
    fruit_size : (A, C) the simulated fruit's mean equatorial and polar semi-axes, metres (None: the
        thesis's 44.5 / 37.5 mm); written to the session's ``fruit`` key, which perception and
        fusion follow.
    scale : image scale of the simulated rig (1 = 640×480).
    method : perception method (see ``pipeline.perceive.METHODS``).
    dense : dense-stereo estimates for left detections without a stereo match
        (``PerceptionConfig.dense``, :mod:`pipeline.dense`), as ``citrusmap map`` makes them.
    mask_edges : stereo estimates for left detections without a right match from the right
        image's fruit mask (``PerceptionConfig.mask_edges``), as ``citrusmap map`` makes them.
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
    look_when_empty : when the arm finds no fruit at a map fruit's place, the camera looks at that
        place, as after a pick (a view centred on it from the side the rig saw it from): a fruit
        placed from a partly hidden fit is often 5–9 cm off along its line of sight, and a close
        view of its real place measures it afresh.  Off by default: over demo seeds 1–32 it picked
        as many fruit as without it (1023 of 1024) and found 163 places empty against 149
        (docs/demo.md, "A look at each place found empty").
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
    fruit_size: tuple[float, float] | None = None
    method: str = "best"  # stereo where a fruit is matched in both images, else statistical (as `citrusmap map`)
    mask_edges: bool = True  # a left detection without a right match: its outline against the right mask first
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
    look_when_empty: bool = False  # a view of the place where the arm found no fruit (opt-in, docs/demo.md)
    try_clear_radii: float = 1.5  # … except within this many of its radii of a picked fruit
    roadmap_milestones: int | None = 500  # planner roadmap size (None: PlannerConfig's time budget)

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["displacement_m"] = list(self.displacement_m)
        d["plan_statuses"] = list(self.plan_statuses)
        if self.fruit_size is None:
            del d["fruit_size"]  # so that a run made before the option continues as it was
        else:
            d["fruit_size"] = [float(x) for x in self.fruit_size]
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
    rrd_bytes: int = 0                                       # all recording segments together
    recordings: list[str] = field(default_factory=list)      # the recording's files, in order
    status: str = "done"


# --------------------------------------------------------------------------- manifest
def _manifest(seed: int, config: DemoConfig) -> dict:
    return {"format": f"citrusmap-demo/{MANIFEST_VERSION}", "seed": int(seed), "config": config.as_dict(),
            "status": "running", "stage": "start", "steps": []}


def _write_manifest(out: Path, m: dict) -> None:
    tmp = out / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(m, indent=1))
    tmp.replace(out / MANIFEST)  # atomic: a killed run leaves the old or the new manifest


def check_config(seed, config: DemoConfig) -> None:
    """Refuse a seed or scan size the simulator cannot take, before anything is written.

    ``citrusmap demo`` checks its flags first (and names them); this guards library callers, so
    that a bad configuration never leaves a manifest behind that blocks the corrected run.
    """
    from .sim import check_numbers  # the scan is a simulated session

    check_numbers(seed, config.n_fruits, config.n_views, config.scale, DemoError,
                  names=("seed", "DemoConfig.n_fruits", "DemoConfig.n_views", "DemoConfig.scale"))


def segment_files(out: Path) -> list[Path]:
    """The run's recording files in order: ``demo.rrd``, then ``demo-2.rrd`` … ."""
    first = [out / RECORDING] if (out / RECORDING).is_file() else []
    more = [p for p in out.glob("demo-*.rrd") if SEGMENT.fullmatch(p.name)] if out.is_dir() else []
    return first + sorted(more, key=lambda p: int(SEGMENT.fullmatch(p.name).group(1)))


def next_recording(out: Path) -> Path:
    """Where this invocation records: ``demo.rrd``, or the next free ``demo-N.rrd`` when an earlier
    invocation of this run recorded already (a file sink starts its file afresh: overwriting
    would lose the steps recorded before)."""
    if not (out / RECORDING).exists():
        return out / RECORDING
    k = 2
    while (out / f"demo-{k}.rrd").exists():
        k += 1
    return out / f"demo-{k}.rrd"


def _demo_files(out: Path) -> list[str]:
    """Names of the demo's outputs present in ``out`` (recording segments included)."""
    if not out.is_dir():
        return []
    names = [n for n in OUTPUTS if (out / n).exists() or (out / n).is_symlink()]
    return names + [p.name for p in segment_files(out)[1:] if p.name not in names]


def _listing(out: Path, names: list[str] | None = None, most: int = 5) -> str:
    """'a, b and 3 more': what a refused folder holds (all of it, or ``names``)."""
    names = sorted(p.name for p in out.iterdir()) if names is None else names
    return ", ".join(names[:most]) + (f" and {len(names) - most} more" if len(names) > most else "")


def _not_a_demo_folder(out: Path, why: str) -> DemoError:
    """The refusal for a folder whose files the demo cannot tell from the user's (so it neither
    writes into it nor deletes anything there)."""
    return DemoError(f"{out}: does not look like a demo output folder ({why}); choose another --out, "
                     f"or delete what is in it yourself")


def _read_manifest(out: Path) -> dict | None:
    """The run manifest in ``out``, or None when there is none.

    Raises DemoError for a ``run.json`` that this demo did not write (unreadable, or another
    format): the folder is then not known to be the demo's, so nothing in it is deleted either.
    """
    path = out / MANIFEST
    if not path.is_file():
        return None
    try:
        have = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _not_a_demo_folder(out, f"{path} is not a readable run manifest: {exc}") from None
    if not isinstance(have, dict) or not str(have.get("format", "")).startswith("citrusmap-demo/"):
        raise _not_a_demo_folder(out, f"{path} is not a citrusmap demo run manifest")
    return have


def _delete_outputs(out: Path, have: dict | None) -> None:
    """``--fresh``: delete the demo's outputs, but only in a folder that holds a demo run (its
    manifest) or nothing at all: a user's files named like ours must never go."""
    if not out.is_dir() or not any(out.iterdir()):
        return
    if have is None:
        raise _not_a_demo_folder(out, f"no {MANIFEST}, so --fresh deletes nothing in it; it holds {_listing(out)}")
    # the manifest last: a deletion stopped half way still leaves a folder --fresh recognises
    for name in sorted(_demo_files(out), key=lambda n: n == MANIFEST):
        p = out / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


def _check_same_run(out: Path, have: dict, wanted: dict) -> None:
    """Refuse a manifest of another run (different format, seed or configuration)."""
    differs = [k for k in ("format", "seed", "config") if have.get(k) != wanted[k]]
    if not differs:
        return
    detail = "; ".join(f"{k}: folder has {have.get(k)!r}, asked for {wanted[k]!r}" for k in differs if k != "config")
    if "config" in differs:
        have_config = have.get("config") or {}
        keys = sorted(k for k in set(wanted["config"]) | set(have_config)
                      if have_config.get(k) != wanted["config"].get(k))
        detail = (detail + "; " if detail else "") + f"configuration differs in {', '.join(keys)}"
    raise DemoError(f"{out}: holds another demo run ({detail}); pass --fresh to replace it, or choose another --out")


def check_resumable(out: Path, manifest: dict) -> None:
    """Refuse to continue a run whose manifest lacks the map after the scan (written by a
    citrusmap before 2026-12-18 19:00): its report would score the map as it is now as the scan's."""
    if manifest.get("stage", "start") in ("start", "done"):
        return
    if not all("position" in r for r in manifest.get("scan_map", [{}])):
        raise DemoError(f"{out / MANIFEST}: this run was started by an older citrusmap that did not keep the "
                        f"map after the scan, so it cannot be continued correctly; pass --fresh to run it again")


def prepare_output(out: Path, seed: int, config: DemoConfig, mode: str = "auto") -> dict:
    """Decide what to do with ``out`` and return the manifest to work with.

    ``mode``: 'auto' continues a matching run and refuses a different one; 'fresh' deletes the
    demo's outputs in ``out`` first (only when ``out`` holds a demo run, or nothing); 'continue'
    requires a run to continue.  Nothing is written before the checks pass.

    Raises
    ------
    DemoError
        For a bad seed or configuration, when ``out`` holds another run (different seed or
        configuration), files the demo cannot tell from the user's (no manifest of its own), or
        nothing to continue.
    """
    out = Path(out)
    check_config(seed, config)
    if out.exists() and not out.is_dir():
        raise DemoError(f"{out}: exists and is not a folder")
    have = _read_manifest(out)
    if mode == "fresh":
        _delete_outputs(out, have)
        have = None
    wanted = _manifest(seed, config)
    if have is not None:
        _check_same_run(out, have, wanted)
        check_resumable(out, have)
        return have
    if mode == "continue":
        raise DemoError(f"{out / MANIFEST}: no run to continue; run without --continue to start one")
    leftovers = _demo_files(out)
    if leftovers:
        raise _not_a_demo_folder(out, f"{_listing(out, sorted(leftovers))}: named like the demo's outputs, "
                                      f"but no {MANIFEST}")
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
    # one recording id for all segments: the viewer shows the files of a continued run as one
    log = RerunLog(next_recording(out), recording_id=f"citrusmap-demo-{seed}", spawn=spawn, serve_web=serve_web,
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
    segments = segment_files(out)
    result.recordings = [p.name for p in segments]
    result.rrd_bytes = sum(p.stat().st_size for p in segments)
    with run.phases("report"):
        result.seconds = time.perf_counter() - t0
        result.phase_seconds = run.phases.seconds
        write_demo_report(out, result, run.ev, run.truth0, run.scan_fruits, manifest, config, seed, final_fruits,
                          run.continuing)
    # complete only with its report: a run stopped while writing it writes it when continued
    manifest["status"] = manifest["stage"] = "done"
    _write_manifest(out, manifest)
    result.seconds = time.perf_counter() - t0
    echo(f"done in {result.seconds:.0f} s: picked {len(result.picked)}, unreachable {len(result.unreachable)}, "
         f"lost {len(result.lost)}, left on the tree {len(result.left_on_tree)}; recording "
         f"{result.rrd_bytes / 1e6:.1f} MB; report {out / 'report.md'}")
    return result


def _recording_text(result: DemoResult) -> str:
    """The report's words for the recording: one file, or the segments of a continued run."""
    names = result.recordings or [RECORDING]
    if len(names) == 1:
        return f"recording `{names[0]}`"
    return (f"recording in {len(names)} segments, one per invocation (open them together: "
            f"`rerun {' '.join(names)}`)")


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
             + f"; {result.n_views} stereo views; {_recording_text(result)} **{result.rrd_bytes / 1e6:.2f} MB**.", "",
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
