"""Fusion on synthetic observations: accuracy, consistency, association, merges, picking."""
from __future__ import annotations

import numpy as np
import pytest

from fusion.associate import AssociationConfig
from fusion.mapper import Mapper, MapperConfig
from fusion.store import MapStore, MapStoreError
from fusion.synthetic import orbit_views, score_map, synthetic_observations, synthetic_scenario
from pipeline.rig import thesis_rig
from pipeline.session import PoseSigma


def _ingest_all(store, rig, views, **kw):
    mapper = Mapper(store, rig, **kw)
    for v, _true, obs, _truth in views:
        mapper.ingest(v, obs)
    return mapper


@pytest.mark.parametrize("method", ["stereo", "statistical"])
def test_fused_map_beats_single_views_and_is_consistent(tmp_path, method):
    rig, centres, views = synthetic_scenario(seed=1, n_fruits=30, n_views=8, method=method)
    with MapStore(tmp_path / "m.sqlite") as store:
        _ingest_all(store, rig, views)
        fruits = store.fruits()
        score = score_map(fruits, centres)
        single = np.array([np.linalg.norm(o.p_world - centres[t]) for _, _, obs, tr in views for o, t in zip(obs, tr)])
        assert score["recall"] >= 0.95 and score["precision"] >= 0.95
        assert score["rms"] < 0.5 * np.sqrt(np.mean(single ** 2))
        assert score["within_3sigma"] >= 0.9
        # Fused poses are closer to the true poses than the reported ones.
        reported = np.mean([np.linalg.norm(v.world_T_left[:3, 3] - T[:3, 3]) for v, T, _, _ in views])
        fused = np.mean([np.linalg.norm(mv.fused_pose[:3, 3] - T[:3, 3]) for (_, T, _, _), mv in zip(views, store.views())])
        assert fused < reported
        assert all(len(f.seen_from) == f.n_views for f in fruits)


def test_reingest_changes_nothing(tmp_path):
    rig, _, views = synthetic_scenario(seed=2, n_fruits=12, n_views=3)
    with MapStore(tmp_path / "m.sqlite") as store:
        mapper = _ingest_all(store, rig, views)
        before = [(f.id, f.position.tolist(), f.n_views) for f in store.fruits()]
        n_obs = store.db.execute("SELECT COUNT(*) FROM observations").fetchone()[0]
        r = mapper.ingest(views[1][0], views[1][2])
        assert r.skipped
        assert [(f.id, f.position.tolist(), f.n_views) for f in store.fruits()] == before
        assert store.db.execute("SELECT COUNT(*) FROM observations").fetchone()[0] == n_obs


def test_resume_in_new_mapper_equals_uninterrupted_run(tmp_path):
    rig, _, views = synthetic_scenario(seed=3, n_fruits=25, n_views=8, outlier_rate=0.05)
    with MapStore(tmp_path / "one.sqlite") as store:
        _ingest_all(store, rig, views)
        one = {f.id: f for f in store.fruits(include_lost=True)}
    with MapStore(tmp_path / "two.sqlite") as store:
        _ingest_all(store, rig, views[:4])
    with MapStore(tmp_path / "two.sqlite") as store:  # reopened: the graph is rebuilt from the store
        mapper = Mapper(store)  # the rig comes from the map
        for v, _, obs, _ in views[4:]:
            mapper.ingest(v, obs)
        two = {f.id: f for f in store.fruits(include_lost=True)}
    assert one.keys() == two.keys()
    worst = max(np.linalg.norm(one[k].position - two[k].position) for k in one)
    assert worst < 1e-3
    assert all(one[k].status == two[k].status and one[k].n_views == two[k].n_views for k in one)


def test_touching_fruits_stay_two_and_duplicates_merge(tmp_path):
    rig = thesis_rig()
    rng = np.random.default_rng(4)
    sigma = PoseSigma(0.002, np.radians(0.1))
    centres = np.array([[0.0, 0.0, 1.0], [0.082, 0.0, 1.0], [-0.12, 0.0, 1.04]])  # first two touch
    views = orbit_views(4, np.array([0.0, 0.0, 1.0]), 0.8, np.radians(40), rng, sigma)
    # No move stage and a small model σ, and the first view sees fruit 2 shifted by 2 cm: the
    # second view cannot match it, starts a duplicate, and the merge check must join them.
    cfg = MapperConfig(association=AssociationConfig(model_sigma_m=0.001, move_radius_m=0.0))
    with MapStore(tmp_path / "m.sqlite") as store:
        mapper = Mapper(store, rig, cfg)
        for k, (v, T) in enumerate(views):
            seen = centres + (np.array([[0, 0, 0], [0, 0, 0], [0, 0, 0.02]]) if k == 0 else 0.0)
            obs, truth = synthetic_observations(v, T, seen, rig, np.random.default_rng([4, k]))
            assert sorted(truth) == [0, 1, 2]
            r = mapper.ingest(v, obs)
            if k == 1:
                assert r.merged == 1
        fruits = store.fruits()
        assert len(fruits) == 3
        score = score_map(fruits, centres)
        assert score["recall"] == 1.0
        d = np.linalg.norm(fruits[0].position - fruits[1].position)
        assert 0.07 < d < 0.095


def test_picking_moves_and_new_fruit(tmp_path):
    rig, centres, views = synthetic_scenario(seed=5, n_fruits=25, n_views=6)
    rng = np.random.default_rng(55)
    with MapStore(tmp_path / "m.sqlite") as store:
        mapper = _ingest_all(store, rig, views)
        fruits = store.fruits()
        score = score_map(fruits, centres)
        true_of = {fruits[r].id: c for r, c in score["matched"]}
        ids = sorted(true_of)
        picked = ids[:4]
        for fid in picked:
            store.mark_picked(fid)
        with pytest.raises(MapStoreError):
            store.mark_picked("F9999")
        # Re-render: picked fruit gone, three neighbours moved 2–5 cm, one new fruit appears.
        moved = {fid: rng.uniform(0.02, 0.05) * _unit(rng) for fid in ids[4:7]}
        new_centres = centres.copy()
        for fid, off in moved.items():
            new_centres[true_of[fid]] += off
        keep = [i for i in range(len(centres)) if i not in {true_of[f] for f in picked}]
        scene = np.vstack([new_centres[keep], [[0.0, -0.05, 0.78]]])
        new_views = orbit_views(4, np.array([0.0, 0.0, 1.0]), 0.85, np.radians(50), rng, PoseSigma(0.003, np.radians(0.1)))
        for k, (v, T) in enumerate(new_views):
            v.id = f"after{k}"
            obs, _ = synthetic_observations(v, T, scene, rig, np.random.default_rng([5, 100 + k]))
            mapper.ingest(v, obs)
        after = store.fruits()
        status = {f.id: f.status for f in after}
        assert all(status[f] == "picked" for f in picked)
        active = [f for f in after if f.status != "picked"]
        s = score_map(active, scene)
        assert s["precision"] == 1.0 and s["recall"] >= 0.95  # no duplicates, nothing from picked places
        pos = {f.id: f.position for f in after}
        for fid, off in moved.items():  # updated in place, same id
            assert np.linalg.norm(pos[fid] - new_centres[true_of[fid]]) < 0.01
        assert len(after) == len(fruits) + 1


def _unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def test_no_fruit_moves_before_anything_is_picked(tmp_path):
    """A static tree: a good-looking observation 4 cm off a well-mapped fruit is a wrong fit, not a
    moved fruit, until the robot has picked something; after a pick the same evidence moves it."""
    rig = thesis_rig()
    rng = np.random.default_rng(8)
    sigma = PoseSigma(0.002, np.radians(0.1))
    centres = np.array([[0.0, 0.0, 1.0], [0.2, 0.0, 1.0]])
    views = orbit_views(5, np.array([0.1, 0.0, 1.0]), 0.8, np.radians(40), rng, sigma)
    shifted = centres + np.array([[0.0, 0.04, 0.0], [0.0, 0.0, 0.0]])

    def run(pick_second_first: bool):
        with MapStore(tmp_path / f"m{int(pick_second_first)}.sqlite") as store:
            mapper = Mapper(store, rig)
            for k, (v, T) in enumerate(views[:3]):
                obs, _ = synthetic_observations(v, T, centres, rig, np.random.default_rng([8, k]))
                mapper.ingest(v, obs)
            ids = {int(np.argmin(np.linalg.norm(centres - f.position, axis=1))): f.id for f in store.fruits()}
            if pick_second_first:
                store.mark_picked(ids[1])
            v, T = views[3]
            obs, truth = synthetic_observations(v, T, shifted, rig, np.random.default_rng([8, 3]))
            obs = [o for o, t in zip(obs, truth) if t == 0]
            result = mapper.ingest(v, obs)
            return result, {f.id: f.position for f in store.fruits()}[ids[0]]

    result, position = run(pick_second_first=False)
    assert result.ignored == 1 and result.moved == 0
    assert np.linalg.norm(position - centres[0]) < 0.01  # stayed where three views put it
    result, position = run(pick_second_first=True)
    assert result.moved == 1
    assert np.linalg.norm(position - shifted[0]) < 0.01
