"""Evaluation metrics on synthetic maps with known errors."""
from __future__ import annotations

import numpy as np
import pytest

from fusion.model import MapFruit
from pipeline.evaluate import (detection_scores, evaluate_map, match_points,
                               read_truth_views, reference_view, report_markdown, write_plots)
from pipeline.frames import look_at
from pipeline.session import GroundTruthFruit, View


def _view(vid, eye, target):
    return View(vid, None, None, look_at(eye, target))


def test_match_points_gate_and_one_to_one():
    truth = np.array([[0, 0, 0], [0.1, 0, 0], [1, 1, 1]], float)
    est = np.array([[0.09, 0, 0], [0.001, 0, 0], [0.5, 0.5, 0.5], [0.095, 0, 0]])
    m = {tuple(p) for p in match_points(est, truth, gate=0.045)}
    # each truth at most once; the far estimate stays unmatched; est 0 or 3 takes truth 1
    assert (1, 0) in m and (2, 2) not in m
    assert len(m) == 2 and len({j for _, j in m}) == 2
    assert match_points(np.zeros((0, 3)), truth, 0.05).shape == (0, 2)


def test_depth_is_z_of_reference_camera_and_metrics():
    # camera at origin looking along world +y; fruit 1 m in front: depth axis = world y
    views = [_view("near", [0, 0, 0.5], [0, 1, 0.5]), _view("far", [0, -1, 0.5], [0, 1, 0.5])]
    truth = [GroundTruthFruit("t0", np.array([0.0, 1.0, 0.5])), GroundTruthFruit("t1", np.array([0.2, 1.0, 0.5])),
             GroundTruthFruit("t2", np.array([2.0, 2.0, 2.0]))]  # t2 is never mapped
    cov = np.diag([1e-6, 1e-4, 1e-6])  # σ_y = 10 mm
    fruits = [
        MapFruit("F0", truth[0].center + [0, 0.010, 0], cov, "confirmed", 2, "near", "near",
                 seen_from=np.array([[0, 0, 0.5]])),
        MapFruit("F1", truth[1].center + [0.0025, -0.020, 0], cov, "tentative", 1, "near", "near",
                 seen_from=np.array([[0, 0, 0.5], [0, -1, 0.5]])),
        MapFruit("F2", np.array([5.0, 5, 5]), cov, "confirmed", 1, "far", "far"),  # a false fruit
        MapFruit("F3", truth[0].center, cov, "picked", 3, "near", "near"),  # not evaluated
    ]
    ev = evaluate_map(fruits, truth, views)
    s = ev.summary()
    assert s["n_map"] == 3 and s["n_matched"] == 2 and s["count_error"] == 0
    assert s["map_recall"] == pytest.approx(2 / 3) and s["map_precision"] == pytest.approx(2 / 3)
    errs = {e.truth_id: e for e in ev.errors}
    assert errs["t0"].view == "near"
    assert errs["t0"].depth == pytest.approx(1.0)
    assert errs["t0"].error_cam[2] == pytest.approx(0.010)  # depth error along camera z
    assert errs["t1"].depth_error_pct == pytest.approx(2.0)
    assert s["depth_error_pct"] == pytest.approx(1.5)
    assert s["mae_cam_mm"][0] == pytest.approx(1.25)  # |eX| 0 and 2.5 mm
    # Mahalanobis: t0 (1σ) inside, t1 (x 2.5σ, y 2σ) → 6.25 + 4 = 10.25 < 14.16 inside
    assert errs["t1"].mahalanobis2 == pytest.approx(10.25)
    assert s["within_3sigma_mahalanobis"] == 1.0 and s["within_3sigma_axes"] == 1.0
    md = report_markdown(ev)
    assert "mean depth error" in md and "1.500 %" in md and "Definitions" in md
    # recall is over the fruit at least half visible in some view, on both sides of the fraction:
    # t1, matched but never more than a third visible, counts for precision only
    rows = [{"view": "near", "id": "t0", "visible": 0.9}, {"view": "near", "id": "t1", "visible": 0.3},
            {"view": "near", "id": "t2", "visible": 0.6}]
    s = evaluate_map(fruits, truth, views, truth_views=rows).summary()
    assert (s["n_truth_visible"], s["n_matched"], s["n_matched_visible"]) == (2, 2, 1)
    assert s["map_recall"] == pytest.approx(1 / 2) and s["map_precision"] == pytest.approx(2 / 3)


def test_reference_view_falls_back_to_views_that_see_the_fruit():
    from pipeline.rig import thesis_rig
    views = [_view("behind", [0, 2, 0.5], [0, 3, 0.5]), _view("front", [0, 0, 0.5], [0, 1, 0.5])]
    # the 'behind' camera is nearer but looks away from the fruit
    assert reference_view(np.array([0, 1.2, 0.5]), np.zeros((0, 3)), views, thesis_rig()).id == "front"


def test_truth_views_and_detection_scores(tmp_path):
    p = tmp_path / "ground_truth_views.csv"
    p.write_text("view,id,visible_fraction,u,v,radius_px\n"
                 "v0,f0,1.0,100,100,30\nv0,f1,0.3,300,100,30\nv0,f2,0.8,500,100,30\nv1,f0,0.0,,,\n")
    rows = read_truth_views(p)
    assert len(rows) == 4 and rows[3]["u"] is None
    dets = {"v0": np.array([[102, 99], [301, 101], [600, 400]]), "v1": np.zeros((0, 2))}
    d = detection_scores(dets, rows)
    # f0 found, f2 missed; f1 (30 % visible) found but not required; one detection is false
    assert (d["tp"], d["fn"], d["fp"]) == (1, 1, 1)
    assert d["recall"] == 0.5 and d["precision"] == 0.5


def test_plots_written(tmp_path):
    views = [_view("v", [0, 0, 0.5], [0, 1, 0.5])]
    rng = np.random.default_rng(1)
    truth = [GroundTruthFruit(f"t{i}", np.array([rng.uniform(-0.3, 0.3), rng.uniform(0.6, 1.4), 0.5]))
             for i in range(10)]
    fruits = [MapFruit(f"F{i}", t.center + rng.normal(0, 0.003, 3), np.eye(3) * 9e-6, "confirmed", 2, "v", "v")
              for i, t in enumerate(truth)]
    ev = evaluate_map(fruits, truth, views)
    files = write_plots(ev, tmp_path, truth=truth, fruits=fruits)
    assert len(files) == 3
    for name in files.values():
        assert (tmp_path / name).stat().st_size > 5000
    assert ev.summary()["within_3sigma_mahalanobis"] > 0.8


@pytest.mark.parametrize("gate", ["-1", "0", "nan", "inf", "wide"])
def test_cli_rejects_a_gate_that_is_not_a_positive_distance(tmp_path, capsys, gate):
    from pipeline.cli import main

    with pytest.raises(SystemExit) as exc:  # argparse, before any file is opened
        main(["evaluate", str(tmp_path), "--db", str(tmp_path / "map.sqlite"), "--gate", gate])
    assert exc.value.code == 2 and "argument --gate" in capsys.readouterr().err
    assert not (tmp_path / "map.sqlite").exists()


def test_a_map_of_another_session_is_flagged(tmp_path):
    """View ids repeat across sessions: the map's views must match the session's by pose too."""
    from types import SimpleNamespace

    from fusion.mapper import Mapper
    from fusion.store import MapStore
    from fusion.synthetic import synthetic_scenario
    from pipeline.commands.evaluate import _not_this_sessions_map

    rig, _, views = synthetic_scenario(seed=7, n_fruits=5, n_views=2)
    db = tmp_path / "m.sqlite"
    with MapStore(db) as store:
        mapper = Mapper(store, rig, session="scan")
        for v, _, obs, _ in views:
            mapper.ingest(v, obs)
        map_views = store.views()
    same = SimpleNamespace(root=tmp_path / "scan", views=[v for v, *_ in views])
    assert _not_this_sessions_map(db, same, map_views) is None
    other_views = []
    for v, *_ in views:  # the same view ids, other poses: another scan
        T = np.array(v.world_T_left, float)
        T[0, 3] += 0.5
        other_views.append(SimpleNamespace(id=v.id, world_T_left=T))
    other = SimpleNamespace(root=tmp_path / "other", views=other_views)
    assert "holds no view of session" in _not_this_sessions_map(db, other, map_views)


def test_evaluate_opens_the_map_once(tmp_path, capsys, monkeypatch):
    from fusion.mapper import Mapper
    from fusion.store import MapStore
    from fusion.synthetic import synthetic_scenario
    from pipeline.cli import main
    from pipeline.sim import simulate_session

    session = simulate_session("exp2", 0, tmp_path / "session", n_views=1, scale=0.05)
    rig, _, views = synthetic_scenario(seed=7, n_fruits=5, n_views=2)
    db = tmp_path / "map.sqlite"
    with MapStore(db) as store:  # a map of another scan: the command must still say so
        mapper = Mapper(store, rig, session="scan")
        for v, _, obs, _ in views:
            mapper.ingest(v, obs)

    opened = []
    init = MapStore.__init__

    def counting(self, path, create=True):
        opened.append(create)
        init(self, path, create)
    monkeypatch.setattr(MapStore, "__init__", counting)
    assert main(["evaluate", str(session), "--db", str(db), "--out", str(tmp_path / "ev")]) == 0
    assert opened == [False]  # once, and never creating a map
    captured = capsys.readouterr()
    assert "warning: " in captured.err and "holds no view of session" in captured.err
    assert "matched " in captured.out and "wrote " in captured.out
    assert "**Warning**: " in (tmp_path / "ev" / "report.md").read_text()
