"""Picking with the real chain: simulator images → perception ('sim' model) → map.

Two fruits are picked, two neighbours move 3–3.6 cm (branches springing back), the scene is
re-rendered from the scan poses and ingested: no picked fruit comes back, the moved fruits keep
their ids and follow, and no duplicate appears.  Half-scale images keep it quick (≈ 5 s).
"""
from __future__ import annotations

import numpy as np

from fusion.mapper import Mapper
from fusion.store import MapStore
from fusion.synthetic import score_map
from pipeline.perceive import PerceptionConfig, perceive_view
from pipeline.segment import load_model
from pipeline.session import load_session
from pipeline.sim import append_view, build_scenario, write_scenario

PICK = ["f06", "f03"]
MOVE = {"f04": (0.03, 0.0, -0.02), "f05": (-0.025, 0.0, 0.02)}


def test_picked_fruit_stay_gone_and_moved_fruit_follow(tmp_path):
    spec = build_scenario("canopy", 3, n_fruits=8, n_views=3, scale=0.5)
    root = write_scenario(spec, tmp_path / "session")
    model, conf = load_model("sim"), PerceptionConfig(method="both")
    session = load_session(root)
    truth = {g.id: np.array(g.center) for g in session.ground_truth()}
    names = list(truth)
    centres = np.array([truth[t] for t in names])
    with MapStore(tmp_path / "map.sqlite") as store:
        mapper = Mapper(store, session.rig, session="pick")
        for v in session.views:
            mapper.ingest(v, perceive_view(v, session.rig, model, conf).observations)
        before = store.fruits()
        score = score_map(before, centres)
        map_id = {names[c]: before[r].id for r, c in score["matched"]}
        assert set(PICK) | set(MOVE) <= set(map_id), "the scan must map the fruit the test picks and moves"
        for t in PICK:
            store.mark_picked(map_id[t])

        scene = spec.scene.without(PICK).with_displacements(MOVE)
        for k, pose in enumerate(spec.true_poses):
            append_view(root, scene, pose, view_id=f"after{k}", seed=100 + k)
        session = load_session(root)
        for v in session.views[len(spec.true_poses):]:
            mapper.ingest(v, perceive_view(v, session.rig, model, conf).observations)

        after = {f.id: f for f in store.fruits(include_picked=True)}
        assert all(after[map_id[t]].status == "picked" for t in PICK)
        active = [f for f in after.values() if f.status != "picked"]
        for t in PICK:  # nothing active where a picked fruit hung
            assert min(np.linalg.norm(f.position - truth[t]) for f in active) > 0.04
        moved_to = {t: truth[t] + np.array(d) for t, d in MOVE.items()}
        for t, p in moved_to.items():  # same id, followed the fruit
            f = after[map_id[t]]
            assert np.linalg.norm(f.position - p) < 0.02
            assert np.linalg.norm(f.position - p) < np.linalg.norm(f.position - truth[t])
        # No duplicates: every remaining true fruit has at most one active map fruit near it.
        now = {t: moved_to.get(t, c) for t, c in truth.items() if t not in PICK}
        for t, c in now.items():
            assert sum(np.linalg.norm(f.position - c) < 0.025 for f in active) <= 1, t
        assert len(active) <= len(before) - len(PICK)
