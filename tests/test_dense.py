"""Dense stereo depth of a detection's own pixels (pipeline.dense): on in `citrusmap map` and the demo."""
import numpy as np
import pytest

from pipeline import dense
from pipeline.dense import DenseConfig, dense_estimate, depth_for_pair, disparity_range
from pipeline.estimate import DEFAULT_FRUIT, DEFAULT_NOISE, MatchGates, rectified_rig
from pipeline.frames import invert_transform, transform_points
from pipeline.perceive import PerceptionConfig, perceive_images
from pipeline.rig import StereoRig, rectify, thesis_rig
from pipeline.segment import load_model


def _simulated(tmp_path_factory, scenario: str, seed: int, n_views: int):
    sim = pytest.importorskip("pipeline.sim")
    root = tmp_path_factory.mktemp("sim") / scenario
    sim.simulate_session(scenario, seed, root, n_views=n_views)
    return root


@pytest.fixture(scope="module")
def scene_root(tmp_path_factory):
    return _simulated(tmp_path_factory, "exp2", 6, 1)


@pytest.fixture(scope="module")
def view(scene_root):
    from pipeline.session import load_session
    session = load_session(scene_root)
    v = session.views[0]
    truth = [transform_points(invert_transform(v.world_T_left), g.center) for g in session.ground_truth()]
    return session.rig, v, v.load_left(), v.load_right(), truth


def _nearest(p, truth):
    return min(truth, key=lambda c: np.linalg.norm(c - p))


def test_dense_estimate_of_visible_fruit_is_near_the_truth(view):
    """Each fruit's centre from the dense depth of its pixels, within 3 cm (0.65–1.45 m away)."""
    from pipeline.detect import detect_fruits

    rig, v, left, right, truth = view
    dets, mask = detect_fruits(left, rig.left, load_model("sim"), return_mask=True)
    rect = rectified_rig(rig)
    config = DenseConfig()
    depth = depth_for_pair(left, right, rect, config)
    found = 0
    for d in dets:
        est = dense_estimate(d, mask, depth, rect, rig, DEFAULT_FRUIT, DEFAULT_NOISE, config, config.scale)
        if est is None:
            continue
        found += 1
        assert np.linalg.norm(est.p - _nearest(est.p, truth)) < 0.03
        assert est.range_sigma_m > 0 and np.isclose(np.linalg.norm(est.p), est.range_m)
    assert found >= len(truth) - 1
    # no fruit pixels: no estimate
    assert dense_estimate(dets[0], np.zeros_like(mask), depth, rect, rig, DEFAULT_FRUIT, DEFAULT_NOISE,
                          config, config.scale) is None


def test_dense_sigma_across_the_ray_grows_with_the_hidden_outline(view):
    """A partly hidden fruit's fitted centre is off by about half the hidden share × R, whatever
    its depth: with ``across_hidden_gain`` (opt-in) the dense estimate's σ across the ray says so,
    its range and centre stay."""
    from dataclasses import replace

    from pipeline.detect import detect_fruits

    rig, v, left, right, truth = view
    dets, mask = detect_fruits(left, rig.left, load_model("sim"), return_mask=True)
    rect = rectified_rig(rig)
    config = DenseConfig(across_hidden_gain=0.6)
    depth = depth_for_pair(left, right, rect, config)
    R = float(np.mean(DEFAULT_FRUIT.semi_axes))

    def across(est):
        u = est.p / np.linalg.norm(est.p)
        return float(np.sqrt((np.trace(est.cov) - u @ est.cov @ u) / 2))

    checked = 0
    for d in dets:
        half = replace(d, visible_fraction=0.4)
        plain = dense_estimate(half, mask, depth, rect, rig, DEFAULT_FRUIT, DEFAULT_NOISE,
                               replace(config, across_hidden_gain=0.0), config.scale)
        wide = dense_estimate(half, mask, depth, rect, rig, DEFAULT_FRUIT, DEFAULT_NOISE, config, config.scale)
        if plain is None:
            continue
        checked += 1
        assert np.allclose(wide.p, plain.p) and wide.range_sigma_m == plain.range_sigma_m
        assert across(wide) >= config.across_hidden_gain * 0.6 * R - 1e-9  # 60 % of the outline hidden
        assert across(plain) < across(wide)
    assert checked >= 1


def test_perception_adds_dense_observations_where_stereo_failed(view):
    """With every stereo match refused, `dense` gives each detection a dense observation too
    ('both') or instead of its statistical one ('best'); off by default in the library."""
    rig, v, left, right, truth = view
    model = load_model("sim")
    no_match = MatchGates(row_px=-1.0)
    both = perceive_images(v.id, left, right, rig, v.world_T_left, model,
                           PerceptionConfig(method="both", gates=no_match, dense=True))
    dense = [o for o in both.observations if o.method == "dense"]
    stat = [o for o in both.observations if o.method == "statistical"]
    assert not [o for o in both.observations if o.method == "stereo"]
    assert len(dense) >= len(truth) - 1 and len(stat) == len(both.left_detections)
    best = perceive_images(v.id, left, right, rig, v.world_T_left, model,
                           PerceptionConfig(method="best", gates=no_match, dense=True))
    assert sorted(o.method for o in best.observations) == sorted(["dense"] * len(dense) + ["statistical"] * (len(stat) - len(dense)))
    assert len({o.det_id for o in best.observations}) == len(best.observations)  # one per detection
    off = perceive_images(v.id, left, right, rig, v.world_T_left, model, PerceptionConfig(method="both", gates=no_match))
    assert not [o for o in off.observations if o.method == "dense"]


def test_a_stereo_range_the_dense_depth_contradicts_is_left_out(view):
    """With ``DenseConfig.stereo_check_m`` (opt-in), stereo ranges that agree with the dense depth
    of their detection's pixels stay; one moved 10 cm along its ray (a wrong left–right match)
    takes its detection's observations with it; without the check it stays."""
    from dataclasses import replace

    from pipeline.perceive import _with_dense

    rig, v, left, right, truth = view
    config = PerceptionConfig(method="best", dense=True, keep_masks=True, dense_config=DenseConfig(stereo_check_m=0.06))
    res = perceive_images(v.id, left, right, rig, v.world_T_left, load_model("sim"), config)
    stereo = [o for o in res.observations if o.method == "stereo"]
    assert len(stereo) >= len(truth) - 1  # whole fruit: matched, and their ranges agree
    wrong = stereo[0]
    r = float(np.linalg.norm(wrong.p_left))
    doctored = [replace(o, p_left=o.p_left * (r + 0.10) / r) if o is wrong else o for o in res.observations]
    args = (v.id, doctored, res.left_detections, res.left_mask, left, right, rig, v.world_T_left)
    kept = _with_dense(*args, config)
    assert wrong.det_id not in {o.det_id for o in kept}
    assert {o.det_id for o in kept} == {o.det_id for o in res.observations} - {wrong.det_id}
    unchecked = replace(config, dense_config=DenseConfig(stereo_check_m=None))
    assert wrong.det_id in {o.det_id for o in _with_dense(*args, unchecked)}


def test_mapper_takes_dense_over_statistical_for_one_detection(view, tmp_path):
    from fusion.mapper import Mapper
    from fusion.store import MapStore

    rig, v, left, right, truth = view
    res = perceive_images(v.id, left, right, rig, v.world_T_left, load_model("sim"),
                          PerceptionConfig(method="both", gates=MatchGates(row_px=-1.0), dense=True))
    with MapStore(tmp_path / "m.sqlite") as store:
        mapper = Mapper(store, rig)
        chosen, _ = mapper._select(res.observations)
        by_det = {o.det_id: o.method for o in chosen}
        assert set(by_det.values()) <= {"dense", "statistical"} and "dense" in by_det.values()
        assert all(by_det[o.det_id] == "dense" for o in res.observations if o.method == "dense")
        r = mapper.ingest(v, res.observations)
        assert r.new >= 1
        rows = store.db.execute("SELECT method FROM observations WHERE landmark IS NOT NULL").fetchall()
        assert {m for (m,) in rows} <= {"dense", "statistical"}


def test_map_command_uses_dense_estimates_unless_told_not_to(canopy_root, tmp_path, capsys):
    """`citrusmap map` asks perception for dense estimates (canopy fruit the right camera cannot
    match); with `--no-dense` there are none.  Either way the map holds fruit, and the summary
    says how many observations were left out and why, as the map records them."""
    import sqlite3

    from fusion.mapper import REASONS
    from pipeline.cli import main

    root = canopy_root
    methods = {}
    for flag in ([], ["--no-dense"]):
        db = tmp_path / f"m{len(flag)}.sqlite"
        capsys.readouterr()
        assert main(["map", str(root), "--db", str(db), "--no-cloud", *flag]) == 0
        printed = capsys.readouterr().out
        with sqlite3.connect(db) as con:
            methods[not flag] = {m for (m,) in con.execute("SELECT DISTINCT method FROM observations")}
            assert con.execute("SELECT COUNT(*) FROM fruits").fetchone()[0] >= 3
            stored = {}
            for (reason,) in con.execute("SELECT reason FROM observations WHERE reason IS NOT NULL"):
                stored[reason.split(":")[0]] = stored.get(reason.split(":")[0], 0) + 1
            left_out = con.execute("SELECT COUNT(*) FROM observations WHERE action != 'new' AND action != 'match' "
                                   "AND action != 'move'").fetchone()[0]
            n_stored = con.execute("SELECT COUNT(*) FROM observations").fetchone()[0]
        assert sum(stored.values()) == left_out  # every observation left out has its reason …
        assert set(stored) <= set(REASONS)        # … and it is a documented code
        lines = [ln for ln in printed.splitlines() if ln.startswith("left out: ")]
        not_finite = 0
        if stored:
            shown = {code: int(n) for n, code in (item.split() for item in lines[0][len("left out: "):].split(", "))}
            not_finite = shown.pop("not_finite", 0)  # counted, but a non-finite observation cannot be stored
            assert shown == stored
        else:
            assert not lines
        # the estimators' counts add up to what the map stored (and the non-finite ones it could not)
        line = next(ln for ln in printed.splitlines() if ln.startswith("estimates: "))
        estimates = {m: int(n) for n, m in (item.split() for item in line[len("estimates: "):].split(", "))}
        assert sum(estimates.values()) == n_stored + not_finite
        assert ("dense" in estimates) == (not flag)
    assert "dense" in methods[True] and "dense" not in methods[False]


def _fallback_replaced(view, on: bool = True):
    """(an edge-disparity stereo observation made a fallback pair, the observations after the dense
    step with ``fallback_to_dense`` on or off, the stereo observations before)."""
    from dataclasses import replace

    from pipeline.perceive import _with_dense

    rig, v, left, right, truth = view
    config = PerceptionConfig(method="best", dense=True, keep_masks=True,
                              dense_config=DenseConfig(fallback_to_dense=on))
    res = perceive_images(v.id, left, right, rig, v.world_T_left, load_model("sim"), config)
    stereo = [o for o in res.observations if o.method == "stereo" and o.stereo_rho is not None]
    assert len(stereo) >= 2  # whole fruit: their pairs share silhouette edges
    fb = stereo[0]
    doctored = [replace(o, stereo_rho=None) if o is fb else o for o in res.observations]  # no usable edges
    out = _with_dense(v.id, doctored, res.left_detections, res.left_mask, left, right, rig, v.world_T_left, config)
    return fb, {o.det_id: o for o in out}, stereo


def test_a_stereo_pair_without_usable_edges_gives_way_to_its_dense_estimate(view):
    """With ``DenseConfig.fallback_to_dense`` (opt-in), a matched pair whose disparity is its
    two partial fits' centres' (no usable shared edges, so no column correlation) is replaced by
    its left detection's dense estimate, which keeps the right detection; pairs that used the
    edges stay stereo, and with the option off the fallback pair does too."""
    fb, out, stereo = _fallback_replaced(view)
    assert out[fb.det_id].method == "dense" and out[fb.det_id].right is fb.right
    assert np.linalg.norm(out[fb.det_id].p_left - fb.p_left) < 0.05  # the same fruit
    assert all(out[o.det_id].method == "stereo" for o in stereo[1:])
    fb, out, _ = _fallback_replaced(view, on=False)
    assert out[fb.det_id].method == "stereo"


def test_a_dense_estimate_of_a_matched_pair_may_start_a_fruit_at_low_quality(view, tmp_path):
    """A single-camera observation of quality < ``new_statistical_min_quality`` starts no fruit on
    a stereo rig; a dense estimate that stands in for a matched pair (its right detection kept) is
    not single-camera and does."""
    from dataclasses import replace

    from fusion.mapper import Mapper
    from fusion.store import MapStore

    rig, v = view[0], view[1]
    fb, out, _ = _fallback_replaced(view)
    pair = replace(out[fb.det_id], quality=0.3)
    for name, obs, new in (("pair", pair, 1), ("single", replace(pair, right=None), 0)):
        with MapStore(tmp_path / f"{name}.sqlite") as store:
            assert Mapper(store, rig).ingest(v, [obs]).new == new, name
            if not new:
                reasons = {r for (r,) in store.db.execute("SELECT reason FROM observations")}
                assert reasons == {"single_low_quality"}


def test_map_command_says_when_views_are_still_to_come(canopy_root, tmp_path, capsys):
    """`--views 1:99` on a two-view session takes view 1 and says the session has no more yet."""
    from pipeline.cli import main

    assert main(["map", str(canopy_root), "--db", str(tmp_path / "m.sqlite"), "--no-cloud", "--views", "1:99"]) == 0
    out = capsys.readouterr().out
    assert "--views 1:99: the session has views 0..1 so far; taking 1..1" in out
    assert "ingested 1 views" in out
    assert main(["map", str(canopy_root), "--db", str(tmp_path / "n.sqlite"), "--no-cloud", "--views", "0:1"]) == 0
    assert "so far" not in capsys.readouterr().out


def test_exclusive_pixels_keep_a_fruit_behind_another_at_its_own_depth(view):
    """Where two detections' ellipses overlap, the pixels are the front fruit's: a fruit behind it
    that took them would get the front fruit's depth.  ``exclusive_fruit_mask`` leaves each
    detection the pixels only it covers, so the fruit behind keeps its own depth."""
    from dataclasses import replace

    from pipeline.dense import detection_disc, exclusive_fruit_mask
    from pipeline.detect import detect_fruits
    from pipeline.rig import rectify_points

    rig, v, left, right, truth = view
    dets, mask = detect_fruits(left, rig.left, load_model("sim"), return_mask=True)
    rect = rectified_rig(rig)
    config = DenseConfig()
    depth = depth_for_pair(left, right, rect, config)
    plain = {i: dense_estimate(d, mask, depth, rect, rig, DEFAULT_FRUIT, DEFAULT_NOISE, config, config.scale)
             for i, d in enumerate(dets)}
    i = max((i for i in plain if plain[i] is not None), key=lambda i: dets[i].semi_axes[0])
    back, c = dets[i], _nearest(plain[i].p, truth)
    front = replace(back, raw_centroid=back.raw_centroid + np.array([0.7 * back.semi_axes[0], 0.0]))

    def ellipse(d):
        return detection_disc(mask.shape, d) > 0

    # the front fruit's surface, 25 cm nearer, over the shared pixels (and fruit pixels there)
    shared = ellipse(back) & ellipse(front)
    ys, xs = np.nonzero(shared)
    uv = rectify_points(rect, np.column_stack([xs, ys]).astype(float), "left")
    ui = np.clip(np.rint((uv[:, 0] + 0.5) * config.scale - 0.5).astype(int), 0, depth.shape[1] - 1)
    vi = np.clip(np.rint((uv[:, 1] + 0.5) * config.scale - 0.5).astype(int), 0, depth.shape[0] - 1)
    covered = depth.copy()
    covered[vi, ui] = np.nanmedian(depth[vi, ui]) - 0.25
    fruit = mask.copy()
    fruit[shared] = 255
    own = exclusive_fruit_mask(fruit, [back, front])
    assert not own[shared].any() and (own[ellipse(back) & ~shared] == fruit[ellipse(back) & ~shared]).all()
    broken = replace(back, raw_centroid=np.array([np.nan, 1.0]))  # a detection with no ellipse takes nothing
    assert np.array_equal(exclusive_fruit_mask(fruit, [back, front, broken]), own)
    # 256 copies of one ellipse over the same pixels still count as shared (the count must not wrap)
    assert not exclusive_fruit_mask(fruit, [back] * 256)[ellipse(back)].any()

    mixed = dense_estimate(back, fruit, covered, rect, rig, DEFAULT_FRUIT, DEFAULT_NOISE, config, config.scale)
    kept = dense_estimate(back, own, covered, rect, rig, DEFAULT_FRUIT, DEFAULT_NOISE, config, config.scale)
    assert mixed is None or np.linalg.norm(mixed.p - c) > 0.05
    assert kept is not None and np.linalg.norm(kept.p - c) < 0.03


def test_disparity_range_is_capped_at_the_image_width():
    """No disparity exceeds the image width; asking SGBM for more (a baseline in millimetres asks
    for ~500 000) makes cv2.StereoSGBM crash the process."""
    f_b = 869.86 * 0.1518  # the thesis rig, pixels × metres
    assert disparity_range(f_b, 0.25, width=640) == disparity_range(f_b, 0.25) == (0, 544)
    assert disparity_range(1000 * f_b, 0.25, width=640) == (0, 640)
    assert disparity_range(1000 * f_b, 0.25, width=630) == (0, 640)  # rounded up to a multiple of 16
    assert disparity_range(1000 * f_b, 0.25, width=320.5) == (0, 336)
    with pytest.raises(ValueError, match="fx·baseline > 0"):
        disparity_range(float("nan"), 0.25)  # a negative focal length rectifies to NaN


def test_depth_for_pair_asks_sgbm_for_at_most_the_image_width(monkeypatch):
    rig = thesis_rig()
    rect = rectify(StereoRig(rig.left, rig.right, rig.R, rig.T * 1000))  # T written in millimetres
    asked = []

    def matcher(min_disparity, num_disparities, block_size=5):
        asked.append(num_disparities)
        raise RuntimeError("stop before matching")

    monkeypatch.setattr(dense, "sgbm_matcher", matcher)
    config = DenseConfig()
    with pytest.raises(RuntimeError, match="stop before matching"):
        depth_for_pair(np.zeros((480, 640, 3), np.uint8), np.zeros((480, 640, 3), np.uint8), rect, config)
    assert asked == [int(16 * np.ceil(640 * config.scale / 16))]
