"""``citrusmap detect|map|plan --rrd``: Rerun recordings of a real command run,
read back with Rerun's own reader."""
import json

import numpy as np

from pipeline.cli import main
from pipeline.rerun_log import read_recording_summary


# canopy_root: the two-view canopy session of tests/conftest.py


def _fruits(db):
    from fusion.store import MapStore

    with MapStore(db, create=False) as store:
        return store.fruits(include_picked=True, include_lost=True)


def test_map_recording_holds_every_view_and_the_map_it_wrote(canopy_root, tmp_path, capsys):
    """One image, mask and ellipse set per view and camera; the recording's last map is the
    map file's (every fruit not picked, by id); recording changes no estimate."""
    plain, recorded, rrd = tmp_path / "plain.sqlite", tmp_path / "rec.sqlite", tmp_path / "map.rrd"
    assert main(["map", str(canopy_root), "--db", str(plain), "--no-cloud"]) == 0
    assert main(["map", str(canopy_root), "--db", str(recorded), "--no-cloud", "--rrd", str(rrd)]) == 0
    assert f"recording: {rrd} (2 views, " in capsys.readouterr().out
    a, b = _fruits(plain), _fruits(recorded)
    assert [f.id for f in a] == [f.id for f in b] and len(a) >= 3
    assert np.array_equal([f.position for f in a], [f.position for f in b])

    summary = read_recording_summary(rrd)
    for vid in ("v000", "v001"):
        for cam in ("left", "right"):
            base = f"/world/rig/{vid}/{cam}"
            assert summary["rows"][f"{base}/image"]["EncodedImage:blob"] == 1, base
            assert f"{base}/mask" in summary["entities"] and f"{base}/ellipses" in summary["entities"]
        assert f"/world/rig/{vid}/observations" in summary["entities"]
    # the map after each view, and once more at the end
    assert summary["rows"]["/world/map/fruits"]["Ellipsoids3D:centers"] == 3
    labels = summary["last"]["/world/map/fruits"]["Ellipsoids3D:labels"]
    assert sorted(labels) == sorted(f.id for f in b if f.status != "picked")


def test_plan_recording_holds_the_plan_it_wrote(canopy_root, tmp_path, capsys):
    db, plan, rrd = tmp_path / "m.sqlite", tmp_path / "plan.json", tmp_path / "plan.rrd"
    assert main(["map", str(canopy_root), "--db", str(db)]) == 0
    assert main(["plan", "--db", str(db), "-o", str(plan), "--rrd", str(rrd)]) == 0
    assert f"recording: {rrd} (" in capsys.readouterr().out
    doc = json.loads(plan.read_text())
    assert doc["order"]
    last = read_recording_summary(rrd)["last"]
    assert last["/world/plan/order"]["Points3D:labels"] == [f"{k + 1} {fid}" for k, fid in enumerate(doc["order"])]
    assert len(last["/world/plan/path"]["LineStrips3D:strips"]) == len(doc["legs"])
    assert len(last["/world/canopy"]["Points3D:positions"]) > 0
    live = sorted(f.id for f in _fruits(db) if f.status not in ("picked", "lost"))
    assert sorted(last["/world/map/fruits"]["Ellipsoids3D:labels"]) == live
    assert "/world/plan/reach_box" not in last
    boxed = tmp_path / "boxed.rrd"
    assert main(["plan", "--db", str(db), "-o", str(plan), "--rrd", str(boxed),
                 "--reach-box", "-10,-10,-10,10,10,20"]) == 0
    box = read_recording_summary(boxed)["last"]["/world/plan/reach_box"]
    assert np.allclose(box["Boxes3D:centers"], [[0, 0, 5]]) and np.allclose(box["Boxes3D:half_sizes"], [[10, 10, 15]])


def test_recording_never_overwrites_the_map_or_the_plan(canopy_root, tmp_path, capsys):
    db, plan = tmp_path / "m.sqlite", tmp_path / "plan.json"
    assert main(["map", str(canopy_root), "--db", str(db), "--no-cloud", "--views", "0"]) == 0
    before = db.read_bytes()
    capsys.readouterr()
    # the same view again, with another method: nothing changes, and the run says how to re-map it
    assert main(["map", str(canopy_root), "--db", str(db), "--no-cloud", "--views", "0", "--method", "stereo"]) == 0
    out = capsys.readouterr().out
    assert "ingested 0 views (1 already in the map)" in out
    assert "map into a new file or under another --session-name" in out
    assert db.read_bytes() == before
    assert main(["map", str(canopy_root), "--db", str(db), "--no-cloud", "--rrd", str(db)]) == 2
    assert f"--rrd {db}: is the map file" in capsys.readouterr().err
    assert db.read_bytes() == before
    assert main(["plan", "--db", str(db), "-o", str(plan), "--rrd", str(plan)]) == 2
    assert f"--rrd {plan}: is the plan file" in capsys.readouterr().err
    assert not plan.exists() and db.read_bytes() == before


def test_a_recording_that_cannot_be_made_stops_the_command_before_any_work(canopy_root, tmp_path, capsys):
    db = tmp_path / "m.sqlite"
    assert main(["map", str(canopy_root), "--db", str(db), "--no-cloud", "--rrd", str(tmp_path)]) == 2
    assert f"--rrd {tmp_path}: is a folder" in capsys.readouterr().err
    assert not db.exists()   # nothing was mapped, so no map file is left behind
    (tmp_path / "afile").write_text("")
    assert main(["map", str(canopy_root), "--db", str(db), "--no-cloud", "--rrd", str(tmp_path / "afile" / "x.rrd")]) == 2
    assert "afile: exists and is not a folder" in capsys.readouterr().err
    assert not db.exists()
    assert main(["map", str(canopy_root), "--db", str(db), "--no-cloud", "--views", "0"]) == 0
    plan = tmp_path / "plan.json"
    capsys.readouterr()
    assert main(["plan", "--db", str(db), "-o", str(plan), "--rrd", str(tmp_path / "afile" / "x.rrd")]) == 2
    assert "afile: exists and is not a folder" in capsys.readouterr().err
    assert not plan.exists()  # the recording is made before the planning


def test_detect_recording_holds_every_view(canopy_root, tmp_path, capsys):
    """`citrusmap detect --rrd`: each view's images and ellipses, and the observations the CSV holds."""
    from pipeline.observations_io import read_observations

    rrd = tmp_path / "detect.rrd"
    assert main(["detect", str(canopy_root), "--out", str(tmp_path / "d"), "--method", "best", "--rrd", str(rrd)]) == 0
    assert f"recording: {rrd} (2 views, " in capsys.readouterr().out
    rows = read_observations(tmp_path / "d" / "observations.csv")
    summary = read_recording_summary(rrd)
    for k, vid in enumerate(("v000", "v001")):
        for cam in ("left", "right"):
            assert summary["rows"][f"/world/rig/{vid}/{cam}/image"]["EncodedImage:blob"] == 1
        labels = summary["last"][f"/world/rig/{vid}/observations"]["Points3D:labels"]
        assert len(labels) == sum(r.view == vid for r in rows) > 0
