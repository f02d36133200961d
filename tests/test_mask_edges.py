"""A left detection's stereo estimate from the right image's fruit mask (no right detection):
pipeline.edge_disparity.mask_edge_pairs, pipeline.estimate.mask_edge_estimate and the opt-in
PerceptionConfig.mask_edges, on exact sphere silhouettes."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.edge_disparity import mask_edge_pairs, mask_limbs
from pipeline.estimate import MaskEdgeConfig, mask_edge_estimate, rectified_rig, statistical_estimate
from pipeline.perceive import PerceptionConfig, _observation, _with_mask_edges
from pipeline.rig import thesis_rig
from pipeline.silhouette import ellipsoid_detection

from test_edge_disparity import RADIUS, SPHERE, outline  # the matched pairs' edge tests' exact outlines


@pytest.fixture(scope="module")
def rig():
    return thesis_rig()


def right_mask(rig, centres_left):
    """The right camera's raw fruit mask (H, W) uint8 of spheres at ``centres_left`` (left
    frame): every raw pixel whose ray passes within RADIUS of a centre."""
    cam = rig.right
    u, v = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
    rays = cam.rays(cam.undistort_pixels(np.column_stack([u.ravel(), v.ravel()])))
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    inside = np.zeros(len(rays), bool)
    for centre in centres_left:
        c = rig.R @ np.asarray(centre, float) + rig.T
        along = rays @ c
        inside |= (along > 0) & (np.linalg.norm(c) ** 2 - along ** 2 < RADIUS ** 2)
    return (inside.reshape(cam.height, cam.width) * 255).astype(np.uint8)


def left_detection(rig, centre, start_deg=0.0, end_deg=360.0, visible=1.0):
    det = ellipsoid_detection(rig.left, np.asarray(centre, float), [RADIUS] * 3)
    return dataclasses.replace(det, boundary=outline(det, start_deg, end_deg), visible_fraction=visible)


def estimate(rig, det, mask, config=MaskEdgeConfig()):
    stat = statistical_estimate(det, rig.left, SPHERE)
    return mask_edge_estimate(det, mask_limbs(mask, rectified_rig(rig)), rig, float(np.linalg.norm(stat.p)),
                              fruit=SPHERE, config=config)


@pytest.mark.parametrize("centre", [[0.0, 0.0, 0.6], [0.2, -0.1, 0.9], [-0.25, 0.15, 1.3]])
def test_whole_fruit_against_its_right_mask(rig, centre):
    centre = np.array(centre)
    est = estimate(rig, left_detection(rig, centre), right_mask(rig, [centre]))
    assert est is not None and est.stereo_rho is not None
    # whole-pixel limbs of the mask: within a few tenths of a pixel of disparity
    assert abs(est.p[2] - centre[2]) / centre[2] < 0.005
    assert np.linalg.norm(est.p - centre) < 0.01
    assert np.all(np.linalg.eigvalsh(est.cov) > 0)


def test_half_hidden_left_fruit(rig):
    """The left camera sees only the fruit's left half (a leaf on its right): its statistical
    range is off, yet the half outline it has still pairs with the right mask's left limb."""
    centre = np.array([0.1, 0.05, 1.0])
    whole = left_detection(rig, centre)
    det = dataclasses.replace(left_detection(rig, centre, 100.0, 260.0, visible=0.45),  # the fit of what is left
                              centroid=whole.centroid - [3.0, 0.0], semi_axes=whole.semi_axes - 3.0)
    by_size = np.linalg.norm(statistical_estimate(det, rig.left, SPHERE).p)
    assert by_size - np.linalg.norm(centre) > 0.08  # the known-size range: 9 cm long
    est = estimate(rig, det, right_mask(rig, [centre]))
    assert est is not None
    assert abs(est.p[2] - centre[2]) / centre[2] < 0.01


def test_nothing_on_the_right_gives_none(rig):
    centre = np.array([0.0, 0.0, 0.8])
    det = left_detection(rig, centre)
    assert estimate(rig, det, np.zeros((480, 640), np.uint8)) is None
    # a fruit elsewhere on the right (another row band) pairs nothing either
    assert estimate(rig, det, right_mask(rig, [[0.0, 0.3, 0.8]])) is None


def test_two_candidate_disparities_are_refused(rig):
    """Two fruit on the same rows of the right image, both within the searched disparities:
    each pairs as well as the other, so neither is taken."""
    centre = np.array([0.0, 0.0, 0.8])
    det = left_detection(rig, centre)
    rect = rectified_rig(rig)
    limbs = mask_limbs(right_mask(rig, [centre, [-0.02, 0.0, 0.7]]), rect)
    d_true = rect.fx * rect.baseline / (rect.R1 @ centre)[2]
    found = mask_edge_pairs(det, limbs, rect, (0.85 * d_true, 1.6 * d_true))
    assert found is not None and found[2] > MaskEdgeConfig().max_runner_up
    assert estimate(rig, det, right_mask(rig, [centre, [-0.02, 0.0, 0.7]])) is None
    # alone, the same fruit wins clearly
    alone = mask_edge_pairs(det, mask_limbs(right_mask(rig, [centre]), rect), rect, (0.85 * d_true, 1.6 * d_true))
    assert alone[2] <= MaskEdgeConfig().max_runner_up and alone[1] > 0.6


def test_perception_replaces_or_adds(rig):
    """``_with_mask_edges``: a left detection with only a statistical observation gains a stereo
    one; 'best' drops the statistical one, 'both' keeps it; a detection already stereo is kept."""
    centre = np.array([0.05, 0.0, 0.9])
    det = left_detection(rig, centre)
    mask = right_mask(rig, [centre])
    stat = statistical_estimate(det, rig.left, SPHERE)
    world_T_left = np.eye(4)
    obs = [_observation("v", 0, "statistical", det, None, stat, world_T_left)]
    for method, want in (("best", ["stereo"]), ("both", ["stereo", "statistical"])):
        config = PerceptionConfig(method=method, fruit=SPHERE, mask_edges=True)
        out = _with_mask_edges("v", obs, [det], mask, rig, world_T_left, config)
        assert [o.method for o in out] == want
        assert out[0].right is None and abs(out[0].p_world[2] - centre[2]) < 0.005
    # the observation kept as it was when the detection already has a stereo one
    stereo_obs = [dataclasses.replace(obs[0], method="stereo")]
    config = PerceptionConfig(method="best", fruit=SPHERE, mask_edges=True)
    assert _with_mask_edges("v", stereo_obs, [det], mask, rig, world_T_left, config) == stereo_obs
    assert PerceptionConfig().mask_edges is False  # opt-in


def test_search_shifts_are_the_sphere_offsets(rig):
    """The search's per-candidate shifts (all nodes at once) equal :func:`sphere_row_offsets` of
    :func:`sphere_conics` at each node's disparity, as the disparity's correction computes them."""
    from pipeline.edge_disparity import _rectified, _sides, _sphere_shifts, sphere_conics, sphere_row_offsets

    rect = rectified_rig(rig)
    det = left_detection(rig, [0.3, -0.1, 0.9])
    pts, centre = _rectified(det, rect, "left")
    sides = _sides(pts, centre, float(det.semi_axes[1]))
    offset = float(rect.P1[0, 2] - rect.P2[0, 2])
    candidates = np.arange(100.0, 200.0, 0.5)
    shifts = _sphere_shifts(sides, centre, candidates, rect, offset, RADIUS, nodes=6)
    at = np.linspace(candidates[0], candidates[-1], 6)
    for k in (0, 3, 5):
        X = rect.Q @ np.array([centre[0], centre[1], at[k] + offset, 1.0])
        conics = sphere_conics(X[:3] / X[3], RADIUS, rect)
        j = int(np.argmin(np.abs(candidates - at[k])))
        for side, sign, got in zip(sides, (-1.0, 1.0), shifts):
            want = np.nan_to_num(sphere_row_offsets(conics, side[:, 1], np.full(len(side), sign)))
            np.testing.assert_allclose(got[j], want, atol=1e-9)
    assert np.abs(shifts[0]).max() > 0.3  # off axis: the silhouettes' widths differ
    assert all(np.all(s == 0) for s in _sphere_shifts(sides, centre, candidates, rect, offset, 0.0))


def test_detect_command_with_mask_edges(tmp_path):
    """`citrusmap detect --mask-edges` on a simulated canopy pair (real chain): every stereo row
    of the plain run is there unchanged, and the left detections without a right match add rows
    (no right detection) close to a true fruit, each within its own 3σ."""
    from pipeline import sim
    from pipeline.cli import main
    from pipeline.observations_io import read_observations
    from pipeline.session import load_session

    root = tmp_path / "canopy"
    sim.simulate_session("canopy", 3, root, n_fruits=20, n_views=2)
    rows = {}
    for flags in ((), ("--mask-edges",)):
        out = tmp_path / ("with" if flags else "without")
        assert main(["detect", str(root), "--out", str(out), "--method", "stereo", "--model", "sim", *flags]) == 0
        rows[bool(flags)] = {(r.view, r.det): r for r in read_observations(out / "observations.csv")}
    plain, more = rows[False], rows[True]
    assert plain.keys() < more.keys()
    for k, r in plain.items():
        np.testing.assert_array_equal(more[k].xyz, r.xyz)
    centres = np.array([g.center for g in load_session(root).ground_truth()])
    extra = [more[k] for k in more.keys() - plain.keys()]
    assert len(extra) >= 2
    for r in extra:
        assert np.min(np.linalg.norm(centres - r.xyz, axis=1)) < 3 * np.linalg.norm(r.sigma)


def test_one_fruit_cut_in_two_gives_one_estimate(rig):
    """A leaf across a fruit leaves two left detections of it; both pair with the same right limbs.
    Only the better one keeps its right-mask estimate, and none is made beside a matched pair."""
    centre = np.array([0.05, 0.0, 0.9])
    mask = right_mask(rig, [centre])
    upper = dataclasses.replace(left_detection(rig, centre), quality=0.8)
    lower = dataclasses.replace(left_detection(rig, centre), quality=0.6)
    world_T_left = np.eye(4)
    stats = [_observation("v", i, "statistical", d, None, statistical_estimate(d, rig.left, SPHERE), world_T_left)
             for i, d in enumerate((lower, upper))]
    config = PerceptionConfig(method="best", fruit=SPHERE, mask_edges=True)
    out = _with_mask_edges("v", stats, [lower, upper], mask, rig, world_T_left, config)
    assert [(o.det_id, o.method) for o in out] == [(0, "statistical"), (1, "stereo")]
    # beside a matched pair of the same fruit: no right-mask estimate at all
    pair = dataclasses.replace(out[1], det_id=1)
    out = _with_mask_edges("v", [stats[0], pair], [lower, upper], mask, rig, world_T_left, config)
    assert [(o.det_id, o.method) for o in out] == [(0, "statistical"), (1, "stereo")] and out[1] is pair
