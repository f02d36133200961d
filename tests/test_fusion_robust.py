"""Fusion never crashes on valid observations; degenerate ones are rejected; phantom policy."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fusion.mapper import FusionError, Mapper, MapperConfig
from fusion.store import MapStore
from fusion.synthetic import orbit_views, synthetic_observations
from pipeline.rig import thesis_rig
from pipeline.session import PoseSigma

CENTRES = np.array([[0.0, 0.0, 1.0], [0.15, 0.02, 1.05], [-0.12, -0.05, 0.95]])


def _views(n=3, sigma=None, seed=0):
    return orbit_views(n, np.array([0.0, 0.0, 1.0]), 0.8, np.radians(20), np.random.default_rng(seed), sigma)


def _bearing_only(obs):
    """Statistical observations without a range: a landmark seen once has rank-2 information."""
    return [replace(o, method="statistical", stereo_px=None, stereo_sigma_px=None, range_m=None,
                    range_sigma_m=None) for o in obs]


def test_underconstrained_landmark_needs_the_weak_prior(tmp_path):
    """The demo's crash ("Indeterminate linear system … l21"): a landmark with too little
    information from its measurements.  Without the weak landmark prior GTSAM refuses the
    update; the mapper then rolls back, raises FusionError and can go on with the next view."""
    rig = thesis_rig()
    (v0, T0), (v1, T1), _ = _views()  # exact poses (tight priors), as in the demo scan
    obs0, _ = synthetic_observations(v0, T0, CENTRES, rig, np.random.default_rng(1), method="statistical")
    obs1, _ = synthetic_observations(v1, T1, CENTRES, rig, np.random.default_rng(2))
    with MapStore(tmp_path / "off.sqlite") as store:
        mapper = Mapper(store, rig, MapperConfig(landmark_prior_sigma_m=0.0))
        with pytest.raises(FusionError, match="v000"):
            mapper.ingest(v0, _bearing_only(obs0))
        assert store.views() == [] and store.fruits() == []
        assert not mapper.ingest(v1, obs1).skipped  # the map goes on
        assert len(store.fruits()) == 3
    with MapStore(tmp_path / "on.sqlite") as store:
        mapper = Mapper(store, rig)
        r = mapper.ingest(v0, _bearing_only(obs0))
        assert r.new == 3
        r = mapper.ingest(v1, obs1)  # the stereo view pins them down
        fruits = store.fruits()
        assert r.matched == 3 and len(fruits) == 3
        err = [np.min(np.linalg.norm(CENTRES - f.position, axis=1)) for f in fruits]
        assert max(err) < 0.01
        assert all(np.all(np.isfinite(f.covariance)) and np.all(np.linalg.eigvalsh(f.covariance) > 0) for f in fruits)
    with MapStore(tmp_path / "on.sqlite") as store:  # the replay uses the same priors
        again = Mapper(store)
        assert again._landmark_prior == pytest.approx(1.0)
        assert all(np.linalg.norm(again.fruits[f.id].position - f.position) < 1e-9 for f in fruits)


def test_degenerate_observations_are_rejected(tmp_path):
    rig = thesis_rig()
    (v0, T0), = _views(1, PoseSigma(0.003, np.radians(0.1)))
    stereo, _ = synthetic_observations(v0, T0, CENTRES, rig, np.random.default_rng(3))
    stat, _ = synthetic_observations(v0, T0, CENTRES, rig, np.random.default_rng(4), method="statistical")
    bad = [
        replace(stereo[0], stereo_px=stereo[0].stereo_px[[1, 0, 2]]),           # negative disparity
        replace(stat[1], det_id=1, range_sigma_m=0.4 * stat[1].range_m),       # 40 % range σ
        replace(stereo[2], p_world=np.full(3, np.nan)),                         # not finite
    ]
    with MapStore(tmp_path / "m.sqlite") as store:
        r = Mapper(store, rig).ingest(v0, bad)
        assert (r.n_observations, r.rejected, r.new) == (0, 3, 0)
        assert r.reasons == {"bad_stereo": 1, "range_too_uncertain": 1, "not_finite": 1}
        assert store.fruits() == []
        rows = store.db.execute("SELECT action, landmark, reason FROM observations").fetchall()
        # the non-finite one cannot be stored; the others keep why they were left out
        assert [row[:2] for row in rows] == [("rejected", None), ("rejected", None)]
        assert rows[0][2] == "bad_stereo: non-positive disparity"
        assert rows[1][2].startswith("range_too_uncertain: σ ") and rows[1][2].endswith(" m")


def test_low_quality_statistical_observation_starts_no_fruit_on_a_stereo_rig(tmp_path):
    rig = thesis_rig()
    views = _views(2)
    stat, _ = synthetic_observations(views[0][0], views[0][1], CENTRES, rig, np.random.default_rng(5),
                                     method="statistical")
    stat = [replace(o, quality=q) for o, q in zip(stat, (0.9, 0.3, 0.3))]
    with MapStore(tmp_path / "m.sqlite") as store:
        mapper = Mapper(store, rig)
        r = mapper.ingest(views[0][0], stat)
        assert (r.new, r.ignored) == (1, 2)
        assert r.reasons == {"single_low_quality": 2}
        assert len(store.fruits()) == 1
        # … but such an observation still measures a fruit the map has.
        stereo, _ = synthetic_observations(views[1][0], views[1][1], CENTRES, rig, np.random.default_rng(6))
        mapper.ingest(views[1][0], stereo)
        low = replace(stat[1], view_id="x", det_id=0)
        v2 = replace(views[0][0], id="again")
        assert mapper.ingest(v2, [low]).matched == 1


def test_wide_single_camera_range_starts_no_fruit_on_a_stereo_rig(tmp_path):
    """In a view with stereo observations, a single-camera range with σ above
    ``new_single_max_rel_sigma`` of the range (here 15 %, under the 20 % that rejects it outright)
    starts no fruit; it still measures a fruit the map has, and a narrower one starts a fruit.
    In a view without stereo observations (the statistical method alone) it starts a fruit."""
    rig = thesis_rig()
    views = _views(2)
    stereo, _ = synthetic_observations(views[0][0], views[0][1], CENTRES, rig, np.random.default_rng(4))
    stat, _ = synthetic_observations(views[0][0], views[0][1], CENTRES, rig, np.random.default_rng(5),
                                     method="statistical")
    narrow = replace(stat[1], range_sigma_m=0.05 * stat[1].range_m)
    wide = replace(stat[2], range_sigma_m=0.15 * stat[2].range_m)
    config = MapperConfig(new_single_max_rel_sigma=0.1)
    with MapStore(tmp_path / "m.sqlite") as store:
        mapper = Mapper(store, rig, config=config)
        r = mapper.ingest(views[0][0], [stereo[0], narrow, wide])
        assert (r.new, r.ignored, r.rejected) == (2, 1, 0)
        assert r.reasons == {"single_wide_range": 1}
        again, _ = synthetic_observations(views[1][0], views[1][1], CENTRES, rig, np.random.default_rng(6))
        mapper.ingest(views[1][0], again)
        r = mapper.ingest(replace(views[0][0], id="again"), [stereo[0], replace(wide, view_id="again")])
        assert r.matched == 2 and r.ignored == 0
    with MapStore(tmp_path / "statistical.sqlite") as store:
        r = Mapper(store, rig, config=config).ingest(views[0][0], [narrow, wide])
        assert (r.new, r.ignored) == (2, 0)
    # a dense estimate standing in for a matched pair (DenseConfig.fallback_to_dense keeps its
    # right detection) makes the view a stereo one, as the pair it replaced would have
    pair_as_dense = replace(stat[0], method="dense", right=stat[0].left)
    with MapStore(tmp_path / "dense.sqlite") as store:
        r = Mapper(store, rig, config=config).ingest(views[0][0], [pair_as_dense, narrow, wide])
        assert (r.new, r.ignored) == (2, 1)
        assert r.reasons == {"single_wide_range": 1}


def _measures_a_map_fruit(mapper, rig, views, observation) -> bool:
    """After a full stereo view of ``CENTRES`` from ``views[1]``, ``observation`` (of
    ``views[0]``) ingested again in a new view matches a map fruit and is not ignored."""
    again, _ = synthetic_observations(views[1][0], views[1][1], CENTRES, rig, np.random.default_rng(6))
    mapper.ingest(views[1][0], again)
    r = mapper.ingest(replace(views[0][0], id="again"), [replace(observation, view_id="again")])
    return (r.matched, r.ignored) == (1, 0)


def test_poor_centre_pair_starts_no_fruit_but_measures_one(tmp_path):
    """A stereo observation whose disparity is its two centres' (no ``stereo_rho``: the silhouettes
    shared no usable edges) starts a fruit only with ``new_centre_pair_min_quality`` (opt-in); an edge pair
    (``stereo_rho`` set) of the same quality does.  The poor centre pair still measures a fruit
    the map has."""
    rig = thesis_rig()
    views = _views(2)
    stereo, _ = synthetic_observations(views[0][0], views[0][1], CENTRES, rig, np.random.default_rng(4))
    centre_pair = replace(stereo[1], quality=0.5)
    edge_pair = replace(stereo[2], quality=0.5, stereo_rho=0.6)
    with MapStore(tmp_path / "m.sqlite") as store:
        mapper = Mapper(store, rig, MapperConfig(new_centre_pair_min_quality=0.6))
        r = mapper.ingest(views[0][0], [stereo[0], centre_pair, edge_pair])
        assert (r.new, r.ignored) == (2, 1)
        assert r.reasons == {"centre_pair_low_quality": 1}
        assert _measures_a_map_fruit(mapper, rig, views, centre_pair)
    with MapStore(tmp_path / "off.sqlite") as store:  # the default: no such limit
        r = Mapper(store, rig).ingest(views[0][0], [stereo[0], centre_pair, edge_pair])
        assert (r.new, r.ignored) == (3, 0)


def test_stereo_pair_with_a_wide_range_starts_no_fruit_but_measures_one(tmp_path):
    """A stereo observation whose range σ along its line of sight is above
    ``new_stereo_max_rel_sigma`` of its range (here 15 % against a 10 % limit) starts no fruit; a
    narrow one of the same view does, and the wide one still measures a fruit the map has.
    Without the limit (the default) it starts a fruit."""
    rig = thesis_rig()
    views = _views(2)
    stereo, _ = synthetic_observations(views[0][0], views[0][1], CENTRES, rig, np.random.default_rng(4))
    o = stereo[1]
    u = o.p_left / np.linalg.norm(o.p_left)
    scale = 0.15 / (float(np.sqrt(u @ o.cov_left @ u)) / np.linalg.norm(o.p_left))
    wide = replace(o, cov_left=o.cov_left * scale ** 2, cov_world=o.cov_world * scale ** 2,
                   stereo_sigma_px=o.stereo_sigma_px * scale)
    config = MapperConfig(new_stereo_max_rel_sigma=0.1)
    with MapStore(tmp_path / "m.sqlite") as store:
        mapper = Mapper(store, rig, config)
        r = mapper.ingest(views[0][0], [stereo[0], wide, stereo[2]])
        assert (r.new, r.ignored) == (2, 1)
        assert r.reasons == {"stereo_wide_range": 1}
        assert _measures_a_map_fruit(mapper, rig, views, wide)
    with MapStore(tmp_path / "off.sqlite") as store:
        r = Mapper(store, rig).ingest(views[0][0], [stereo[0], wide, stereo[2]])
        assert (r.new, r.ignored) == (3, 0)


def _fit_too_far_then_a_good_one(too_far_m: float, **good_kwargs):
    """(rig, (v0, v1), centre, first, good): stereo observations in ``v0`` of a fruit placed
    ``too_far_m`` too far along ``v1``'s ray to it, and ``good`` observations of the fruit in ``v1``
    (``good_kwargs`` go to :func:`synthetic_observations`)."""
    rig = thesis_rig()
    (v0, T0), (v1, T1) = _views(2)
    centre = CENTRES[:1]
    ray = (centre[0] - T1[:3, 3]) / np.linalg.norm(centre[0] - T1[:3, 3])
    first, _ = synthetic_observations(v0, T0, centre + too_far_m * ray, rig, np.random.default_rng(1),
                                      pixel_sigma=0.1)
    good, _ = synthetic_observations(v1, T1, centre, rig, np.random.default_rng(2), pixel_sigma=0.1, **good_kwargs)
    return rig, (v0, v1), centre, first, good


def test_tentative_fruit_does_not_absorb_a_stereo_observation_unless_asked(tmp_path):
    """A fruit started by one poor stereo fit 6 cm too far, and then a good stereo observation of
    the fruit on its image that gates with it not: a tentative fruit absorbs it only with
    ``bearing_absorb_stereo_tentative``; a confirmed one always does."""
    rig, (v0, v1), centre, first, good = _fit_too_far_then_a_good_one(0.06)
    for quality, absorb_tentative, new in ((0.6, False, 1), (0.6, True, 0), (0.9, False, 0)):
        with MapStore(tmp_path / f"{quality}-{absorb_tentative}.sqlite") as store:
            mapper = Mapper(store, rig, MapperConfig(bearing_absorb_stereo_tentative=absorb_tentative))
            mapper.ingest(v0, [replace(o, quality=quality) for o in first])
            assert [f.status for f in store.fruits()] == ["tentative" if quality < 0.8 else "confirmed"]
            r = mapper.ingest(v1, good)
            assert (r.new, r.matched, r.ignored) == (new, 0, 1 - new)
            if new:
                assert min(np.linalg.norm(f.position - centre[0]) for f in store.fruits()) < 0.005


def test_a_dense_estimate_standing_in_for_a_pair_is_not_absorbed_by_a_tentative_fruit(tmp_path):
    """With ``DenseConfig.fallback_to_dense`` a centre pair gives way to its left detection's dense
    estimate, which keeps the right detection.  On a tentative fruit's image it starts a fruit, as
    the stereo pair would (test above); a dense estimate without a right detection (one camera)
    is absorbed by the tentative fruit and ignored."""
    # the first fit 8 cm too far: beyond the 6 cm within which a fruit could have moved
    rig, (v0, v1), _, first, good = _fit_too_far_then_a_good_one(0.08, method="statistical",
                                                                 range_rel_sigma=0.005)
    for right, new in ((good[0].left, 1), (None, 0)):
        dense = [replace(good[0], method="dense", right=right)]
        with MapStore(tmp_path / f"{new}.sqlite") as store:
            mapper = Mapper(store, rig)
            mapper.ingest(v0, [replace(o, quality=0.6) for o in first])
            assert [f.status for f in store.fruits()] == ["tentative"]
            r = mapper.ingest(v1, dense)
            assert (r.new, r.matched, r.ignored) == (new, 0, 1 - new)
            assert r.reasons == ({} if new else {"on_map_fruit_image": 1})


def test_observation_on_a_map_fruit_with_its_range_far_off_starts_no_fruit(tmp_path):
    """A fit of a half-hidden fruit gives the right bearing and a range 25 cm off: it gates with
    no fruit, but its centre sits on a map fruit's image, so it is ignored, not a duplicate.  An
    observation beside the fruit's image still starts a new fruit."""
    rig = thesis_rig()
    views = _views(3)
    with MapStore(tmp_path / "m.sqlite") as store:
        mapper = Mapper(store, rig)
        for k in range(2):
            obs, _ = synthetic_observations(views[k][0], views[k][1], CENTRES, rig, np.random.default_rng(10 + k))
            mapper.ingest(views[k][0], obs)
        assert len(store.fruits()) == 3
        view, T = views[2]
        camera = T[:3, 3]
        ray = (CENTRES[0] - camera) / np.linalg.norm(CENTRES[0] - camera)
        far = CENTRES[0] + 0.25 * ray                                  # same bearing, range 25 cm off
        beside = far - 0.1 * T[:3, 0]                                  # off the fruit's image
        odd, _ = synthetic_observations(view, T, np.array([far, beside]), rig, np.random.default_rng(3),
                                        pixel_sigma=0.1, range_rel_sigma=0.005)
        r = mapper.ingest(view, odd)
        assert (r.matched, r.new, r.ignored) == (0, 1, 1)
        assert r.reasons == {"on_map_fruit_image": 1}
        assert store.db.execute("SELECT reason FROM observations WHERE action='ignored'").fetchall() == [
            ("on_map_fruit_image",)]
        assert len(store.fruits()) == 4
    # with the rule off, the far one is a second fruit
    with MapStore(tmp_path / "off.sqlite") as store:
        mapper = Mapper(store, rig, MapperConfig(bearing_absorb_frac=0.0))
        for k in range(2):
            obs, _ = synthetic_observations(views[k][0], views[k][1], CENTRES, rig, np.random.default_rng(10 + k))
            mapper.ingest(views[k][0], obs)
        assert mapper.ingest(view, odd).new == 2
    # bearing_absorb_skip_edge_stereo: a stereo estimate from shared silhouette edges (it carries a
    # column correlation) measures its range, so it is a fruit behind or in front; a centre pair is not
    edge = [replace(odd[0], stereo_rho=0.4), odd[1]]
    for pair, new in ((edge, 2), (odd, 1)):
        with MapStore(tmp_path / f"edge{new}.sqlite") as store:
            mapper = Mapper(store, rig, MapperConfig(bearing_absorb_skip_edge_stereo=True))
            for k in range(2):
                obs, _ = synthetic_observations(views[k][0], views[k][1], CENTRES, rig, np.random.default_rng(10 + k))
                mapper.ingest(views[k][0], obs)
            assert mapper.ingest(view, pair).new == new


def test_single_camera_estimate_beside_a_picked_fruit_starts_no_fruit(tmp_path):
    """After a pick, the picked fruit's neighbours are seen around its empty place, and a
    single-camera range is often 5–10 cm off: a statistical estimate 6 cm from the picked fruit
    starts no fruit (it is stored as ignored).  A stereo estimate there still does (a fruit that
    was hidden behind the picked one).  With ``picked_clear_radius_m=0`` the statistical one
    starts a fruit, and the stereo one then measures it."""
    rig = thesis_rig()
    views = _views(3)
    spot = CENTRES[0] + np.array([0.0, 0.06, 0.0])  # 6 cm from the picked fruit, beyond its 4 cm absorb radius
    for radius, expect_new in ((None, (0, 1)), (0.0, (1, 0))):
        config = MapperConfig() if radius is None else MapperConfig(picked_clear_radius_m=radius)
        with MapStore(tmp_path / f"m{radius}.sqlite") as store:
            mapper = Mapper(store, rig, config)
            for k in range(2):
                obs, _ = synthetic_observations(views[k][0], views[k][1], CENTRES, rig, np.random.default_rng(20 + k))
                mapper.ingest(views[k][0], obs)
            picked = min(store.fruits(), key=lambda f: np.linalg.norm(f.position - CENTRES[0]))
            store.mark_picked(picked.id)
            view, T = views[2]
            got = []
            for method, vid in (("statistical", "after-stat"), ("stereo", "after-stereo")):
                obs, _ = synthetic_observations(replace(view, id=vid), T, spot[None], rig, np.random.default_rng(4),
                                                method=method, pixel_sigma=0.1, range_rel_sigma=0.005)
                assert len(obs) == 1 and obs[0].method == method
                r = mapper.ingest(replace(view, id=vid), obs)
                got.append(r.new)
                if radius is None and method == "statistical":
                    assert r.reasons == {"single_near_picked": 1}
            assert tuple(got) == expect_new, (radius, got)


def test_confirmation_by_sigma(tmp_path):
    """With ``confirm_sigma_m`` a fruit is confirmed when its reported σ is within it, whatever the
    count of views: one stereo view of middling quality places a fruit to a few millimetres and
    confirms it; two single-camera estimates from one place leave it ~6 cm deep and tentative.
    Such a fruit, seen in two views, is not lost when later views miss it.  With
    ``confirm_sigma_m=None`` the counting rule decides (two views, or one stereo view ≥ 0.8)."""
    rig = thesis_rig()
    views = _views(5)
    stereo, _ = synthetic_observations(views[0][0], views[0][1], CENTRES[:1], rig, np.random.default_rng(30))
    stereo = [replace(o, quality=0.5) for o in stereo]
    wide = []  # the second fruit seen twice from the same place, range σ 8 %
    for k, vid in enumerate(("a", "b")):
        obs, _ = synthetic_observations(replace(views[1][0], id=vid), views[1][1], CENTRES[1:2], rig,
                                        np.random.default_rng(31 + k), method="statistical", range_rel_sigma=0.08)
        wide.append((replace(views[1][0], id=vid), [replace(o, quality=0.9) for o in obs]))
    for sigma, expect in ((0.03, ("confirmed", "tentative")), (None, ("tentative", "confirmed"))):
        with MapStore(tmp_path / f"m{sigma}.sqlite") as store:
            mapper = Mapper(store, rig, MapperConfig(confirm_sigma_m=sigma))
            mapper.ingest(views[0][0], stereo)
            for view, obs in wide:
                mapper.ingest(view, obs)
            fruits = store.fruits()
            assert len(fruits) == 2
            near = [min(fruits, key=lambda f: np.linalg.norm(f.position - c)) for c in CENTRES[:2]]
            assert (near[0].status, near[1].status) == expect, sigma
            s = [np.sqrt(np.trace(f.covariance)) for f in near]
            assert s[0] < 0.03 < s[1]
            assert near[1].n_views == 2
            for view, T in views[2:]:  # views that see the second fruit and measure only the first
                obs, _ = synthetic_observations(view, T, CENTRES[:1], rig, np.random.default_rng(40))
                mapper.ingest(view, obs)
            assert mapper.fruits[near[1].id].n_missed >= 3  # predicted in view, not seen
            assert {f.id: f.status for f in store.fruits(include_lost=True)}[near[1].id] == expect[1]
