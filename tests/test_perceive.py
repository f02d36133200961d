"""Per-view perception: detections → observations, CSV round trip, bad images, a simulated session."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pipeline.estimate import FruitModel
from pipeline.frames import look_at, transform_points
from pipeline.observations_io import (COLUMNS, ObservationsFileError, read_observations,
                                      write_observations)
from pipeline.perceive import PerceptionConfig, estimate_view, perceive_images
from pipeline.rig import thesis_rig
from pipeline.silhouette import ellipsoid_detection

SPHERE = FruitModel(semi_axes=(0.0445, 0.0445, 0.0445))  # the test fruit are spheres
FRUITS = [np.array([0.05, -0.06, 0.7]), np.array([-0.15, -0.05, 0.9]), np.array([0.08, 0.08, 0.55])]


@pytest.fixture(scope="module")
def rig():
    return thesis_rig()


def detections(rig, fruits):
    left = [ellipsoid_detection(rig.left, c, [0.0445] * 3) for c in fruits]
    right = [ellipsoid_detection(rig.right, rig.R @ c + rig.T, [0.0445] * 3, rotation=rig.R, name="right")
             for c in fruits]
    return left, right


def test_estimate_view_methods(rig):
    world_T_left = look_at([0.0, -1.0, 1.0], [0.0, 0.0, 1.0])
    left, right = detections(rig, FRUITS)
    right = right[::-1]  # the matcher must sort this out
    obs, matches = estimate_view("v0", left, right, rig, world_T_left, PerceptionConfig(method="both", fruit=SPHERE))
    assert sorted(matches) == [(0, 2), (1, 1), (2, 0)]
    assert len(obs) == 6 and {o.method for o in obs} == {"stereo", "statistical"}
    for o in obs:
        truth = FRUITS[o.det_id]
        assert np.linalg.norm(o.p_left - truth) < 0.035  # size prior 1.5 mm ⇒ statistical within ~3 %
        assert np.allclose(o.p_world, transform_points(world_T_left, o.p_left))
        R = world_T_left[:3, :3]
        assert np.allclose(o.cov_world, R @ o.cov_left @ R.T)
        assert np.all(np.linalg.eigvalsh(o.cov_left) > 0)
        assert o.bearing_px.shape == (2,) and o.bearing_sigma_px > 0
        if o.method == "stereo":
            assert np.linalg.norm(o.p_left - truth) < 1e-6
            assert o.right is not None and o.stereo_px.shape == (3,) and np.all(o.stereo_sigma_px > 0)
            assert o.range_m is None
        else:
            assert o.right is None and o.stereo_px is None and o.range_sigma_m > 0
    best, _ = estimate_view("v0", left[:2], right[2:], rig, world_T_left, PerceptionConfig(method="best", fruit=SPHERE))
    assert [o.method for o in best] == ["stereo", "statistical"]  # only fruit 0 is in the right list
    stat, m = estimate_view("v0", left, None, rig, world_T_left, PerceptionConfig(method="stereo"))
    assert stat == [] and m == []


def test_a_fruit_without_an_outline_of_its_own_is_not_paired(rig):
    """A detection with no visible boundary (a fruit the highlight pass placed from its highlight
    alone, with its neighbours' size) takes no part in stereo matching: it gets a statistical
    estimate only, and its right partner stays unpaired, while the other fruit pair as before."""
    world_T_left = look_at([0.0, -1.0, 1.0], [0.0, 0.0, 1.0])
    left, right = detections(rig, FRUITS)
    left[1] = replace(left[1], visible_fraction=0.0, boundary=np.zeros((0, 2)))
    obs, matches = estimate_view("v0", left, right, rig, world_T_left, PerceptionConfig(method="best", fruit=SPHERE))
    assert sorted(matches) == [(0, 0), (2, 2)]
    assert [o.method for o in obs] == ["stereo", "statistical", "stereo"]


def test_a_silhouette_too_big_for_its_measured_range_loses_its_observations(rig):
    """With ``max_size_ratio``, a detection whose silhouette is larger than a fruit at its stereo
    range allows (a clump of fruit under one ellipse) loses all its observations; whole fruit of
    the prior's size keep theirs."""
    from dataclasses import replace

    from pipeline.perceive import _without_oversized

    left, right = detections(rig, FRUITS)
    obs, _ = estimate_view("v0", left, right, rig, np.eye(4), PerceptionConfig(method="both", fruit=SPHERE))
    assert _without_oversized(obs, rig, SPHERE, 1.3) == obs
    # one fruit's detections drawn 1.5× too big, its stereo range as before (a clump's hull)
    clump = next(o for o in obs if o.method == "stereo")
    big = replace(clump.left, semi_axes=1.5 * clump.left.semi_axes)
    doctored = [replace(o, left=big) if o.det_id == clump.det_id else o for o in obs]
    kept = _without_oversized(doctored, rig, SPHERE, 1.3)
    assert {o.det_id for o in kept} == {o.det_id for o in obs} - {clump.det_id}
    assert _without_oversized(doctored, rig, SPHERE, 1.6) == doctored


def test_csv_round_trip(tmp_path, rig):
    world_T_left = look_at([0.1, -1.0, 1.2], [0.0, 0.0, 1.0])
    left, right = detections(rig, FRUITS)
    obs, _ = estimate_view("view 1", left, right, rig, world_T_left, PerceptionConfig(method="both", fruit=SPHERE))
    path = write_observations(tmp_path / "out" / "observations.csv", obs)
    assert path.read_text().splitlines()[0] == ",".join(COLUMNS)
    recs = read_observations(path)
    assert len(recs) == len(obs)
    for r, o in zip(recs, obs):
        assert (r.view, r.det, r.method) == (o.view_id, o.det_id, o.method)
        assert np.allclose(r.xyz, o.p_world, atol=1e-6)
        assert np.allclose(r.sigma, np.sqrt(np.diag(o.cov_world)), atol=1e-6)
        assert np.allclose([r.u, r.v], o.left.raw_centroid, atol=1e-3)
        assert r.major_px == pytest.approx(o.left.semi_axes[0], abs=1e-3)
    bad = tmp_path / "bad.csv"
    bad.write_text(",".join(COLUMNS) + "\nv0,0,stereo,1,2,3,4,5,x,7,8,9,10,11,0.5\n")
    with pytest.raises(ObservationsFileError, match="line 2: column 'x'"):
        read_observations(bad)
    with pytest.raises(ObservationsFileError, match="not found"):
        read_observations(tmp_path / "missing.csv")


@pytest.fixture(scope="module")
def orange_model():
    from pipeline.segment import train_lda
    rng = np.random.default_rng(0)
    fruit = np.clip(rng.normal([20, 120, 230], 12, (500, 3)), 0, 255)  # BGR orange
    background = np.clip(np.vstack([rng.normal([40, 110, 40], 20, (400, 3)),
                                    rng.normal([60, 60, 60], 30, (400, 3))]), 0, 255)
    return train_lda(fruit, background)


def draw_pair(rig, fruits, background=(40, 100, 40)):
    """Flat-shaded orange discs drawn from the exact silhouettes (raw pixels) of both cameras."""
    from pipeline.overlay import ellipse_raw_outline
    images = []
    for cam, name in ((rig.left, "left"), (rig.right, "right")):
        img = np.zeros((480, 640, 3), np.uint8)
        img[:] = background
        for c in fruits:
            p = c if name == "left" else rig.R @ c + rig.T
            det = ellipsoid_detection(cam, p, [0.0445] * 3, rotation=None if name == "left" else rig.R)
            import cv2
            poly = np.round(ellipse_raw_outline(det, cam, 180) * 16).astype(np.int32)
            cv2.fillPoly(img, [poly], (20, 120, 230), cv2.LINE_8, 4)
        images.append(img)
    return images


def test_perceive_images_on_drawn_fruit(rig, orange_model):
    left, right = draw_pair(rig, FRUITS)
    res = perceive_images("v0", left, right, rig, np.eye(4), orange_model,
                          PerceptionConfig(method="both", keep_masks=True, fruit=SPHERE))
    assert len(res.left_detections) == 3 and len(res.matches) == 3
    assert res.left_mask is not None and res.left_mask.dtype == np.uint8 and res.left_mask.shape == (480, 640)
    for o in res.observations:
        truth = min(FRUITS, key=lambda c: np.linalg.norm(c - o.p_left))
        err = np.linalg.norm(o.p_left - truth)
        assert err < (0.01 if o.method == "stereo" else 0.04), (o.method, err)
        assert err < 3 * np.sqrt(np.linalg.eigvalsh(o.cov_left).max()) + 1e-3


@pytest.mark.parametrize("kind", ["black", "saturated", "no fruit", "one pixel"])
def test_bad_images_give_empty_results(rig, orange_model, kind):
    img = np.zeros((480, 640, 3), np.uint8)
    if kind == "saturated":
        img[:] = 255
    elif kind == "no fruit":
        img[:] = (40, 100, 40)
    elif kind == "one pixel":
        img[:] = (40, 100, 40)
        img[240, 320] = (20, 120, 230)
    res = perceive_images("v", img, img.copy(), rig, np.eye(4), orange_model, PerceptionConfig(keep_masks=True))
    assert res.observations == [] and res.matches == []
    as_map = PerceptionConfig(method="best", dense=True, mask_edges=True)  # as `citrusmap map` perceives
    assert perceive_images("v", img, img.copy(), rig, np.eye(4), orange_model, as_map).observations == []
    res = perceive_images("v", None, None, rig, np.eye(4), orange_model)
    assert res.observations == []


@pytest.mark.parametrize("kind", ["float", "smaller"])
def test_dense_estimates_skip_a_right_image_sgbm_cannot_take(rig, orange_model, kind):
    """A right image of another type or size than the left: the left's estimates still come, with
    no dense ones and no exception."""
    left, _ = draw_pair(rig, FRUITS)
    _, right = draw_pair(rig, FRUITS[:2])  # the third fruit has no right match: a dense estimate is tried
    right = right.astype(np.float32) if kind == "float" else right[:240, :320].copy()
    for mask_edges in (False, True):  # nor from the right mask (of another size: not paired)
        res = perceive_images("v", left, right, rig, np.eye(4), orange_model,
                              PerceptionConfig(method="best", fruit=SPHERE, dense=True, mask_edges=mask_edges))
        assert len(res.observations) == len(res.left_detections) == 3
        assert all(o.method != "dense" for o in res.observations)


@pytest.fixture(scope="module")
def small_session(tmp_path_factory):
    sim = pytest.importorskip("pipeline.sim")
    root = tmp_path_factory.mktemp("sim") / "exp2"
    sim.simulate_session("exp2", 5, root, n_views=2, scale=0.5)
    return root


def test_detect_command_end_to_end(small_session, tmp_path):
    """citrusmap detect on a small simulated session: every fruit observed by both methods,
    stereo within 1 % and statistical within 8 % of the distance (or their 3σ); overlays written."""
    from pipeline.cli import main
    from pipeline.session import load_session
    out = tmp_path / "det"
    (out / "overlays").mkdir(parents=True)
    (out / "overlays" / "v007.png").write_bytes(b"from another session's run")  # stale: removed
    assert main(["detect", str(small_session), "--out", str(out), "--overlays", "--model", "sim"]) == 0
    recs = read_observations(out / "observations.csv")
    session = load_session(small_session)
    truth = {g.id: g.center for g in session.ground_truth()}
    assert sorted(p.name for p in (out / "overlays").iterdir()) == ["v000.png", "v001.png"]
    for view in session.views:
        cam_pos = view.world_T_left[:3, 3]
        for method, tol in (("stereo", 0.01), ("statistical", 0.08)):
            got = [r for r in recs if r.view == view.id and r.method == method]
            # fruit near the image edge may be outside the other camera's view at this scale
            assert len(got) >= (len(truth) if method == "statistical" else len(truth) - 1), (view.id, method)
            for r in got:
                c = min(truth.values(), key=lambda c: np.linalg.norm(r.xyz - c))
                # within the tolerance, or (a partly cut-off fruit) within its own 3σ
                bound = max(tol * np.linalg.norm(c - cam_pos), 3 * np.linalg.norm(r.sigma))
                assert np.linalg.norm(r.xyz - c) < bound, (view.id, method, r)
                assert np.all(r.sigma > 0)


def test_detect_command_stereo_disparity_choice(small_session, tmp_path):
    """--stereo-disparity centres gives the thesis's centre disparity; on these whole fruit both
    sources agree to a few mm, and the edges' estimates are within 1 % of the distance (or their
    3σ for a fruit cut by the image border) as the default's are above."""
    from pipeline.cli import main
    from pipeline.session import load_session
    session = load_session(small_session)
    truth = [g.center for g in session.ground_truth()]
    rows = {}
    for choice in ("edges", "centres"):
        out = tmp_path / choice
        assert main(["detect", str(small_session), "--out", str(out), "--method", "stereo", "--model", "sim",
                     "--stereo-disparity", choice]) == 0
        rows[choice] = {(r.view, r.det): r for r in read_observations(out / "observations.csv")}
    assert rows["edges"] and rows["edges"].keys() == rows["centres"].keys()
    gaps = [np.linalg.norm(rows["edges"][k].xyz - rows["centres"][k].xyz) for k in rows["edges"]]
    assert 0.0 < np.median(gaps) < 0.003
    cam = {v.id: v.world_T_left[:3, 3] for v in session.views}
    for (view, _), r in rows["edges"].items():
        c = min(truth, key=lambda c: np.linalg.norm(r.xyz - c))
        assert np.linalg.norm(r.xyz - c) < max(0.01 * np.linalg.norm(c - cam[view]), 3 * np.linalg.norm(r.sigma))


def test_a_sessions_fruit_size_reaches_perception(tmp_path):
    """Mandarin-sized fruit (30 / 27 mm semi-axes) simulated with `--fruit-size`: the session's
    `fruit` key makes `citrusmap detect` expect them. With it every fruit is matched in stereo
    within 1 % of its distance and the known-size ranges are within 15 %; with the key removed
    (the thesis's 44.5 mm fruit expected) the ranges come out 43–53 % long and no pair is
    matched (measured)."""
    import yaml

    from pipeline.cli import main
    from pipeline.session import FruitPrior, load_session

    root = tmp_path / "small"
    assert main(["simulate", "--scenario", "exp2", "--seed", "5", "--views", "2", "--scale", "0.5",
                 "--fruit-size", "0.030,0.027", "--out", str(root)]) == 0
    session = load_session(root)
    assert session.fruit == FruitPrior((0.030, 0.030, 0.027), 0.0015)
    truth = [g.center for g in session.ground_truth()]

    def range_errors(session_root, out):
        assert main(["detect", str(session_root), "--out", str(out), "--model", "sim"]) == 0
        errors = {"stereo": [], "statistical": []}
        cams = {v.id: v.world_T_left[:3, 3] for v in load_session(session_root).views}  # exp2: exact poses
        for r in read_observations(out / "observations.csv"):
            cam = cams[r.view]
            c = min(truth, key=lambda c: np.linalg.norm(np.cross(r.xyz - cam, c - cam)) / np.linalg.norm(c - cam))
            errors[r.method].append(np.linalg.norm(r.xyz - cam) / np.linalg.norm(c - cam) - 1.0)
        return {k: np.array(v) for k, v in errors.items()}

    with_key = range_errors(root, tmp_path / "with")
    assert len(with_key["stereo"]) >= 2 * (len(truth) - 1)
    assert np.all(np.abs(with_key["stereo"]) < 0.01)
    assert len(with_key["statistical"]) >= 2 * len(truth) and np.all(np.abs(with_key["statistical"]) < 0.15)

    meta = yaml.safe_load((root / "session.yaml").read_text())
    meta.pop("fruit")
    (root / "session.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    without = range_errors(root, tmp_path / "without")
    assert len(without["stereo"]) == 0
    assert len(without["statistical"]) >= 2 * len(truth) and np.median(without["statistical"]) > 0.3


def test_a_sessions_working_distance_reaches_perception(tmp_path):
    """exp2 backed away to 20 views: its last two views see the four fruit at 1.55–2.16 m. The
    detector's default distance range (0.25–1.6 m) drops the two beyond 1.85 m as too small;
    the session's `working_distance: [0.25, 2.5]` finds all four in both views, in stereo within
    1 % of their distance (measured: two of four without the key, four with it)."""
    import yaml

    from pipeline.cli import main
    from pipeline.perceive import PerceptionConfig, for_session
    from pipeline.session import load_session

    root = tmp_path / "far"
    assert main(["simulate", "--scenario", "exp2", "--seed", "1", "--views", "20", "--scale", "0.5",
                 "--out", str(root)]) == 0
    meta = yaml.safe_load((root / "session.yaml").read_text())
    meta["views"] = meta["views"][-2:]  # the two farthest
    (root / "session.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    truth = [g.center for g in load_session(root).ground_truth()]

    def stereo_range_errors(out):
        assert main(["detect", str(root), "--out", str(out), "--model", "sim", "--method", "stereo"]) == 0
        cams = {v.id: v.world_T_left[:3, 3] for v in load_session(root).views}  # exp2: exact poses
        errors = []
        for r in read_observations(out / "observations.csv"):
            cam = cams[r.view]
            c = min(truth, key=lambda c: np.linalg.norm(r.xyz - c))
            errors.append(np.linalg.norm(r.xyz - cam) / np.linalg.norm(c - cam) - 1.0)
        return np.array(errors)

    assert len(stereo_range_errors(tmp_path / "default")) <= 2 * (len(truth) - 1)
    meta["working_distance"] = [0.25, 2.5]
    (root / "session.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    session = load_session(root)
    config = for_session(PerceptionConfig(), session)
    assert config.detect_config.distance_m == (0.25, 2.5) and config.dense_config.min_depth_m == 0.25
    with_key = stereo_range_errors(tmp_path / "with")
    assert len(with_key) == 2 * len(truth) and np.all(np.abs(with_key) < 0.01)
