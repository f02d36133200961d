"""A small demo end to end: simulate, map, plan, pick until done; the outputs and the .rrd."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.demo import VERIFY_PREFIX, DemoConfig, DemoError, prepare_output, run_demo
from pipeline.demo_run import neighbour_displacements, sweep_poses, verification_pose
from pipeline.frames import look_at

SMALL = dict(n_fruits=5, n_views=3)
#: the end-to-end test's run: one sweep of two views keeps it quick
SMALL_RUN = dict(SMALL, max_sweeps=1, sweep_views=2)


def test_verification_pose_centres_the_fruit():
    scan = [look_at([x, 0, 1.2], [x, 1, 1.2]) for x in (-0.1, 0.0, 0.1)]
    fruit = np.array([0.23, 1.0, 1.3])
    T = verification_pose(fruit, scan)
    assert np.allclose(T[:3, :3], scan[2][:3, :3])  # the scan view that had it nearest its axis
    p = np.linalg.inv(T) @ np.r_[fruit, 1]
    assert np.allclose(p[:2], 0, atol=1e-9) and p[2] == pytest.approx(1.0)


def test_sweep_poses_spread_over_the_scan_and_shifted():
    scan = [look_at([x, 0, 1.2], [x, 1, 1.2]) for x in np.arange(8) * 0.1]
    poses = sweep_poses(scan, 4, 0.05)
    assert len(poses) == 4
    assert np.allclose([T[0, 3] for T in poses], [0.05, 0.25, 0.55, 0.75])  # views 0, 2, 5, 7 moved 5 cm along x
    for T in poses:
        assert np.allclose(T[:3, :3], scan[0][:3, :3])
    assert len(sweep_poses(scan[:2], 4, 0.0)) == 2  # never more views than the scan had


def test_neighbour_displacements_lengths_and_radius():
    from pipeline.sim.scenarios import build_scenario
    scene = build_scenario("canopy", 3, n_fruits=12, n_views=2).scene
    c = scene.fruits[0].center
    moves = neighbour_displacements(scene, c, 0.15, (0.01, 0.03), np.random.default_rng(0))
    assert moves
    for fid, d in moves.items():
        assert np.linalg.norm(scene.fruit(fid).center - c) <= 0.15
        assert 0.01 <= np.linalg.norm(d) <= 0.03


def test_manifest_refuses_another_run(tmp_path):
    out = tmp_path / "out"
    prepare_output(out, 1, DemoConfig(**SMALL))
    assert prepare_output(out, 1, DemoConfig(**SMALL))["seed"] == 1  # same run: continue
    with pytest.raises(DemoError, match="another demo run.*seed"):
        prepare_output(out, 2, DemoConfig(**SMALL))
    with pytest.raises(DemoError, match="configuration differs in n_fruits"):
        prepare_output(out, 1, DemoConfig(n_fruits=6, n_views=3))
    assert prepare_output(out, 2, DemoConfig(**SMALL), mode="fresh")["seed"] == 2
    other = tmp_path / "other"
    other.mkdir()
    (other / "map.sqlite").write_text("not ours")
    with pytest.raises(DemoError, match="no run.json"):
        prepare_output(other, 1, DemoConfig(**SMALL))
    with pytest.raises(DemoError, match="no run to continue"):
        prepare_output(tmp_path / "empty", 1, DemoConfig(**SMALL), mode="continue")


@pytest.fixture
def no_demo_run(monkeypatch):
    """The demo must refuse before it starts: starting it fails the test at once (instead of
    deleting, or running for minutes)."""
    from pipeline.demo_run import DemoRun

    def started(self):
        raise AssertionError("the demo started")
    monkeypatch.setattr(DemoRun, "simulate_scan", started)


def test_fresh_deletes_only_a_demo_run(tmp_path, capsys, no_demo_run):
    """--fresh deletes a demo run's outputs, and nothing in a folder without a demo manifest;
    the refusals name the folder and do not recommend --fresh."""
    from pipeline.cli import main

    user = tmp_path / "u"
    (user / "session").mkdir(parents=True)
    (user / "report.md").write_text("mine")
    (user / "session" / "notes.txt").write_text("mine too")
    foreign = tmp_path / "j"
    foreign.mkdir()
    (foreign / "run.json").write_text('{"job": 1}')  # another tool's manifest
    for folder in (user, foreign):
        for fresh in ([], ["--fresh"]):
            assert main(["demo", "--out", str(folder), *fresh]) == 2
            err = capsys.readouterr().err
            assert f"{folder}: does not look like a demo output folder" in err, err
            assert "pass --fresh" not in err and "Traceback" not in err
    assert (user / "report.md").read_text() == "mine" and (user / "session" / "notes.txt").is_file()
    assert (foreign / "run.json").read_text() == '{"job": 1}'

    demo = tmp_path / "d"
    prepare_output(demo, 1, DemoConfig(**SMALL))
    for name in ("report.md", "demo.rrd", "demo-2.rrd"):
        (demo / name).write_text("of the demo")
    (demo / "notes.txt").write_text("mine")
    assert prepare_output(demo, 2, DemoConfig(**SMALL), mode="fresh")["seed"] == 2
    assert sorted(p.name for p in demo.iterdir()) == ["notes.txt", "run.json"]


@pytest.mark.parametrize("args, says", [
    (["--seed", "-5"], "--seed -5: must be a non-negative integer"),
    (["--scale", "nan"], "--scale nan: must be between 0.05 and 4"),
    (["--scale", "0"], "--scale 0.0: must be between 0.05 and 4"),
    (["--scale", "-1"], "--scale -1.0: must be between 0.05 and 4"),
    (["--fruits", "-3"], "--fruits -3: must be a positive integer"),
    (["--views", "0"], "--views 0: must be a positive integer"),
    (["--fruits", "100000000"], "--fruits 100000000: must be at most 500"),
    (["--views", "100000000"], "--views 100000000: must be at most 200"),
])
def test_bad_numbers_name_their_flag_and_write_nothing(tmp_path, capsys, no_demo_run, args, says):
    from pipeline.cli import main

    out = tmp_path / "d"
    assert main(["demo", "--out", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert says in err and "Traceback" not in err, err
    assert not out.exists()


def test_rejected_configuration_leaves_no_manifest(tmp_path, capsys):
    """A refused run writes nothing, so the corrected run is not taken for another run."""
    from pipeline.cli import main

    out = tmp_path / "d3"
    assert main(["demo", "--out", str(out), "--fruits", "-3"]) == 2
    assert "--fruits -3" in capsys.readouterr().err
    assert not out.exists()
    # the library refuses before writing too, naming its own field
    for seed, config, says in ((1, DemoConfig(n_fruits=-3), "n_fruits -3"), (-5, DemoConfig(), "seed -5"),
                               (1, DemoConfig(scale=float("nan")), "scale nan"),
                               (1, DemoConfig(n_views=10 ** 8), "n_views 100000000")):
        with pytest.raises(DemoError, match=says):
            prepare_output(out, seed, config)
        assert not out.exists()
    assert prepare_output(out, 7, DemoConfig(n_fruits=3, n_views=2))["stage"] == "start"


@pytest.fixture(scope="module")
def detector(tmp_path_factory):
    """The shipped default model when present, else one trained on a simulated view's id buffer."""
    from pipeline.segment import DEFAULT_MODEL_PATH, save_model, train_lda
    if DEFAULT_MODEL_PATH.is_file():
        return None
    from pipeline.sim.render import render_view
    from pipeline.sim.scenarios import build_scenario
    spec = build_scenario("canopy", 99, n_fruits=12, n_views=2)
    r = render_view(spec.scene, spec.rig, spec.true_poses[0], 0)
    m = (r.fruit_ids_left >= 0).ravel()
    px = r.left.reshape(-1, 3)
    return str(save_model(train_lda(px[m], px[~m][::4], "rgb"), tmp_path_factory.mktemp("model") / "sim.json"))


@pytest.mark.slow
def test_small_demo_end_to_end(tmp_path, detector, monkeypatch):
    from fusion.store import MapStore
    from pipeline.rerun_log import read_recording_summary
    from pipeline.session import load_session

    from fusion.mapper import Mapper

    out = tmp_path / "out"
    # without dense or right-mask estimates: with either no fruit of this small scan stays
    # tentative, and this run must exercise the close verification views (the run below, stopped
    # mid-pick, keeps the defaults)
    config = DemoConfig(**SMALL_RUN, detector=detector, dense=False, mask_edges=False)
    lines = []
    # fusion failing on a view must not end the run: the view is logged and skipped
    ingest = Mapper.ingest

    def flaky_ingest(self, view, observations, **kw):
        if view.id == "p001":
            raise RuntimeError("Indeterminate linear system (injected)")
        return ingest(self, view, observations, **kw)

    monkeypatch.setattr(Mapper, "ingest", flaky_ingest)
    result = run_demo(out, 5, config, echo=lines.append)
    assert result.status == "done"
    assert "p001" in {v.id for v in load_session(out / "session").views}  # step 1 picked a fruit
    assert result.skipped_views == ["p001"]
    assert any("p001: fusion failed" in line for line in lines)
    for name in ("demo.rrd", "map.sqlite", "plan.json", "report.md", "run.json", "session/session.yaml"):
        assert (out / name).exists(), name
    manifest = json.loads((out / "run.json").read_text())
    assert manifest["status"] == "done" and len(manifest["steps"]) >= 1

    with MapStore(out / "map.sqlite") as store:
        final = store.fruits(include_picked=True, include_lost=True)
        assert not store.has_view("demo", "p001")
    live = {f.id for f in final if f.status == "confirmed"}
    # every fruit left in the map is one the planner reported unreachable
    assert live <= set(result.unreachable)
    assert result.picked, "nothing was picked"
    assert {f.id for f in final if f.status == "picked"} == set(result.picked)
    assert result.reappeared == []
    assert set(result.missed) <= set(result.left_on_tree)
    assert any(st["action"] == "sweep" for st in manifest["steps"])
    # before leaving, each candidate seen once and never confirmed was tried once (or is unreachable),
    # and none of them is a spot the robot had already found empty
    assert "final_tries" in manifest
    tried = [st["map_id"] for st in manifest["steps"] if st.get("last_try")]
    assert sorted(tried) == sorted(set(tried)) and set(tried) <= set(manifest["final_tries"])
    assert set(manifest["final_tries"]) <= set(tried) | set(result.unreachable)
    empty_before = {st["map_id"] for st in manifest["steps"] if st["action"] == "pick" and not st["truth_id"]
                    and not st.get("last_try")}
    assert not empty_before & set(manifest["final_tries"])
    assert set(result.tried) == set(tried)
    # a fruit seen in one view only was looked at once more, from close by, before the run ended
    # (unless it was first seen in such a close view)
    verified = {i for st in manifest["steps"] if st["action"] == "verify" for i in st["verified"]}
    assert verified
    assert {f.id for f in final if f.status == "tentative" and not f.first_seen.startswith(VERIFY_PREFIX)} <= verified
    session_views = {v.id for v in load_session(out / "session").views}
    assert all(set(st["views"]) <= session_views for st in manifest["steps"] if st["action"] == "verify")
    s = result.summary
    assert s["n_matched"] >= 1 and np.isfinite(s["depth_error_pct"])
    report = (out / "report.md").read_text()
    assert "mean depth error" in report and "demo.rrd" in report

    # the recording, read back with Rerun's own reader
    session = load_session(out / "session")
    rec = read_recording_summary(out / "demo.rrd")
    for view in session.views:
        for cam in ("left", "right"):
            assert rec["rows"][f"/world/rig/{view.id}/{cam}/image"]["EncodedImage:blob"] == 1
        assert f"/world/rig/{view.id}" in rec["entities"]
    for e in ("/world/map/fruits", "/world/truth/fruits", "/world/canopy", "/world/plan/path", "/log"):
        assert e in rec["entities"], e
    last_map = rec["last"]["/world/map/fruits"].get("Ellipsoids3D:centers", [])
    assert len(last_map) == sum(f.status in ("confirmed", "tentative", "lost") for f in final)
    assert len(rec["last"]["/world/map/picked"]["Points3D:positions"]) == len(result.picked)

    # running again: already complete; another seed: refused; deleting the folder: runs again
    again = run_demo(out, 5, config, echo=lines.append)
    assert again.status == "already complete"
    with pytest.raises(DemoError):
        run_demo(out, 6, config, echo=lines.append)


@pytest.mark.parametrize("no_side", [False, True])
def test_a_place_found_empty_is_looked_at(tmp_path, detector, monkeypatch, no_side):
    """When the arm finds no fruit at a map fruit's place, the camera takes a view of that place
    (``look_when_empty``), which the map takes in; the fruit the map had placed there was marked
    lost.  The first pick is made to find its place empty (its fruit stays on the tree).  A place
    no scan view looks towards (``no_side``) is not looked at, and the run goes on."""
    import pipeline.demo_run as demo_run
    from fusion.store import MapStore
    from pipeline.demo import DemoError
    from pipeline.session import load_session

    real = demo_run._true_fruit_of
    forced = []
    if no_side:
        real_pose = demo_run.verification_pose

        def no_view_of_the_empty_place(position, *args, **kw):
            import sys
            if sys._getframe(1).f_code.co_name == "pick" and len(forced) == 1:
                forced.append("refused")
                raise DemoError("no scan view looks towards the fruit")
            return real_pose(position, *args, **kw)

        monkeypatch.setattr(demo_run, "verification_pose", no_view_of_the_empty_place)

    def first_pick_finds_nothing(fruit, scene, *args, **kw):
        import sys
        if not forced and sys._getframe(1).f_code.co_name == "pick":
            forced.append(fruit.id)
            return None
        return real(fruit, scene, *args, **kw)

    monkeypatch.setattr(demo_run, "_true_fruit_of", first_pick_finds_nothing)
    out = tmp_path / "out"
    config = DemoConfig(**SMALL, max_sweeps=0, verify_tentative=False, try_unconfirmed=False, detector=detector,
                        dense=False, mask_edges=False, look_when_empty=True)
    result = run_demo(out, 5, config, echo=lambda *_: None)
    assert result.status == "done" and forced
    first = json.loads((out / "run.json").read_text())["steps"][0]
    assert (first["step"], first["map_id"], first["truth_id"]) == (1, forced[0], None)
    assert forced[0] in result.lost
    assert ("p001" in {v.id for v in load_session(out / "session").views}) is not no_side
    with MapStore(out / "map.sqlite") as store:
        assert store.has_view("demo", "p001") is not no_side
        assert {f.id: f.status for f in store.fruits(include_lost=True)}[forced[0]] == "lost"
    assert forced[1:] == (["refused"] if no_side else [])


@pytest.mark.slow
def test_demo_stopped_mid_pick_continues_and_counts_the_whole_run(tmp_path, detector, monkeypatch):
    """A run that stops inside a pick (after the map marked the fruit picked, before the step was
    recorded) redoes that pick when continued: no fruit is lost or picked twice, and the report
    counts the whole run."""
    import pipeline.demo_run as demo_run
    from fusion.store import MapStore

    out = tmp_path / "out"
    config = DemoConfig(**SMALL, max_sweeps=0, verify_tentative=False, try_unconfirmed=False, detector=detector)
    real = demo_run.neighbour_displacements
    calls = []

    def stop_on_second_pick(*args, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt("stopped mid-pick (injected)")
        return real(*args, **kw)

    monkeypatch.setattr(demo_run, "neighbour_displacements", stop_on_second_pick)
    with pytest.raises(KeyboardInterrupt):
        run_demo(out, 5, config, echo=lambda line: None)
    stopped = json.loads((out / "run.json").read_text())
    pending = stopped["pending_pick"]
    assert pending["step"] == len(stopped["steps"]) + 1
    with MapStore(out / "map.sqlite") as store:  # the map already has it picked
        assert {f.id: f.status for f in store.fruits(include_picked=True)}[pending["map_id"]] == "picked"

    monkeypatch.setattr(demo_run, "neighbour_displacements", real)
    result = run_demo(out, 5, config, echo=lambda line: None)
    assert result.status == "done"
    manifest = json.loads((out / "run.json").read_text())
    assert "pending_pick" not in manifest
    picks = [st for st in manifest["steps"] if st["action"] == "pick"]
    redone = next(st for st in picks if st["step"] == pending["step"])
    assert redone["map_id"] == pending["map_id"] and redone["truth_id"]
    truth_ids = [st["truth_id"] for st in picks if st["truth_id"]]
    assert len(truth_ids) == len(set(truth_ids))  # no fruit picked twice
    with MapStore(out / "map.sqlite") as store:
        picked = {f.id for f in store.fruits(include_picked=True) if f.status == "picked"}
    assert picked == {st["map_id"] for st in picks if st["truth_id"]} == set(result.picked)
    assert len(result.picked) == len(truth_ids) >= 2  # the whole run, not this invocation


@pytest.mark.slow
def test_demo_stopped_at_the_plans_last_pick_finishes_it_and_keeps_the_scan(tmp_path, detector, monkeypatch):
    """A run stopped inside the pick of its plan's last fruit (as by Ctrl-C), then continued:
    the pick is finished although nothing is left to plan (the step limit comes from the first
    plan), the first recording is kept (the continuation records into demo-2.rrd), and the scan
    is scored on the map as the scan left it, not as it is now."""
    import pipeline.demo_run as demo_run
    from pipeline.demo_run import DemoRun
    from pipeline.rerun_log import read_recording_summary

    out = tmp_path / "out"
    # seed 3 plans all 5 fruit at once; a step limit of the plan's size (+2) is what a limit
    # counted from the empty plan left after the stop falls short of
    config = DemoConfig(**SMALL, max_sweeps=0, verify_tentative=False, try_unconfirmed=False, detector=detector,
                        max_steps_factor=1.0)
    real_pick, real_moves = DemoRun.pick, demo_run.neighbour_displacements

    def stop(*args, **kw):
        raise KeyboardInterrupt("stopped mid-pick (injected)")

    def pick(self, step_no, fid):
        if self.order == [fid]:  # the plan's last fruit: stop after the map marked it picked
            monkeypatch.setattr(demo_run, "neighbour_displacements", stop)
        return real_pick(self, step_no, fid)

    monkeypatch.setattr(DemoRun, "pick", pick)
    first, second = [], []
    with pytest.raises(KeyboardInterrupt):
        run_demo(out, 3, config, echo=first.append)
    pending = json.loads((out / "run.json").read_text())["pending_pick"]
    assert pending["step"] == 5
    recorded = (out / "demo.rrd").read_bytes()

    monkeypatch.setattr(DemoRun, "pick", real_pick)
    monkeypatch.setattr(demo_run, "neighbour_displacements", real_moves)
    result = run_demo(out, 3, config, echo=second.append)
    assert result.status == "done"
    manifest = json.loads((out / "run.json").read_text())
    assert "pending_pick" not in manifest
    redone = next(st for st in manifest["steps"] if st["step"] == pending["step"])
    assert redone["map_id"] == pending["map_id"] and redone["truth_id"]
    assert redone["truth_id"] not in result.left_on_tree
    assert len(result.picked) == 5 and result.left_on_tree == []  # as the run of this seed that is not stopped
    # the first invocation's recording is untouched; the second has the finished pick's view
    assert (out / "demo.rrd").read_bytes() == recorded
    assert result.recordings == ["demo.rrd", "demo-2.rrd"]
    rec = read_recording_summary(out / "demo-2.rrd")
    assert rec["rows"][f"/world/rig/p{pending['step']:03d}/left/image"]["EncodedImage:blob"] == 1
    assert "/world/rig/v000/left/image" not in rec["rows"]  # the scan is in the first file
    assert "demo-2.rrd" in (out / "report.md").read_text()
    # the scan's evaluation: the same map, the same figures
    scan_line = [line for line in first if line.startswith("scan mapped")]
    assert scan_line and scan_line == [line for line in second if line.startswith("scan mapped")]


def test_last_tries_leave_out_only_a_picked_fruits_own_place():
    """A never-confirmed candidate within ``try_clear_radii`` of its radius of a picked fruit's
    centre is that fruit seen before the pick and gets no try; one at a touching neighbour's
    distance (about two radii) does, and so does one elsewhere, unless the arm found it empty."""
    from types import SimpleNamespace

    from pipeline.demo_run import DemoRun

    r = 0.04
    fruits = [SimpleNamespace(id=i, status=s, position=np.array(p, float), radius=r) for i, s, p in (
        ("stale", "lost", [1.2 * r, 0, 1]),        # 1.2 radii from the picked centre
        ("neighbour", "tentative", [1.9 * r, 0, 1]),  # touching distance: another fruit
        ("far", "tentative", [0.5, 0, 1]),
        ("empty", "tentative", [-0.5, 0, 1]),       # the arm already found nothing there
        ("sure", "confirmed", [0.3, 0, 1]))]
    run = DemoRun.__new__(DemoRun)
    run.store = SimpleNamespace(fruits=lambda include_picked, include_lost: fruits)
    run.result = SimpleNamespace(lost=["empty"])
    run.picked_places = [np.array([0.0, 0, 1])]
    run.config = DemoConfig()
    assert [f.id for f in run.last_try_candidates()] == ["neighbour", "far"]
    run.config = DemoConfig(try_clear_radii=2.0)  # the rule before 2026-12-14
    assert [f.id for f in run.last_try_candidates()] == ["far"]


def test_reappeared_is_judged_on_the_final_map():
    """A map fruit first seen after a pick and left near the emptied place counts (live off any
    true fruit, or found empty later); one seen before the pick, one that ended on a real
    neighbour, a picked one and one far away do not."""
    from types import SimpleNamespace

    from pipeline.demo_run import reappeared_at_empty_places

    place = np.array([0.0, 0.0, 1.0])
    neighbour = np.array([0.08, 0.0, 1.0])
    scene = SimpleNamespace(fruits=[SimpleNamespace(id="f01", center=neighbour)])
    fruits = [SimpleNamespace(id=i, status=s, position=np.array(p, float), first_seen=v) for i, s, p, v in (
        ("phantom", "tentative", [0.01, 0, 1], "p001"),       # spawned by the empty place
        ("found_empty", "lost", [0.0, 0.02, 1], "s02"),      # spawned later, then found empty
        ("on_neighbour", "confirmed", [0.075, 0, 1], "p001"),  # first near the place, now on f01
        ("before", "tentative", [0.01, 0, 1], "v03"),         # seen before the pick
        ("the_pick", "picked", [0.0, 0, 1], "v01"),
        ("far", "tentative", [0.5, 0, 1], "p001"))]
    view_index = {v: k for k, v in enumerate(["v01", "v02", "v03", "p001", "s02"])}
    got = reappeared_at_empty_places(fruits, scene, [("p001", place)], view_index)
    assert got == ["phantom", "found_empty"]
    # with no pick before their first sighting nothing counts
    assert reappeared_at_empty_places(fruits, scene, [("s02", place + 1)], view_index) == []


def test_the_demos_fruit_size_reaches_the_scan_and_the_manifest(tmp_path):
    """``demo --fruit-size``: the scan holds fruit of that size and says so in its ``fruit`` key
    (which perception and fusion follow); a run without the option keeps the manifest it had."""
    from pipeline.demo_run import DemoRun
    from pipeline.session import load_session

    assert "fruit_size" not in DemoConfig().as_dict()  # runs made before the option continue
    out = tmp_path / "out"
    small = DemoConfig(**SMALL, fruit_size=(0.030, 0.027))
    manifest = prepare_output(out, 1, small)
    assert manifest["config"]["fruit_size"] == [0.030, 0.027]
    with pytest.raises(DemoError, match="configuration differs in fruit_size"):
        prepare_output(out, 1, DemoConfig(**SMALL))
    run = DemoRun(out, 1, small, manifest, echo=lambda line: None)
    run.simulate_scan()
    assert load_session(out / "session").fruit.semi_axes == (0.030, 0.030, 0.027)
    assert np.mean([f.semi_axes[0] for f in run.scene.fruits]) == pytest.approx(0.030, abs=0.002)
