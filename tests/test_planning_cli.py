"""``citrusmap plan`` on a small map file."""
import json

import numpy as np

from fusion.store import MapStore
from pipeline.cli import main
from planning.synthetic import make_canopy


def _write_map(path, sc, picked=(), wide=()):
    """Fruit placed to 1 cm per axis; those in ``wide`` to 10 cm (a single-camera range)."""
    with MapStore(path) as store:
        with store.transaction():
            for k, f in enumerate(sc.fruits):
                var = 0.1 ** 2 if f.id in wide else 0.01 ** 2
                store.db.execute(
                    "INSERT INTO fruits(id, x, y, z, cov, status, first_seen, last_seen, n_views, epoch, landmark,"
                    " radius, n_missed) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
                    (f.id, *map(float, f.position), json.dumps((var * np.eye(3)).ravel().tolist()),
                     "picked" if f.id in picked else "confirmed", f.first_seen, f.last_seen, 1, 0, k, f.radius, 0))
        store.put_cloud("canopy", sc.canopy)


def test_cli_plan_writes_json_and_compares(tmp_path, capsys):
    sc = make_canopy(10, seed=2)
    db = tmp_path / "map.sqlite"
    _write_map(db, sc, picked={sc.fruits[0].id})
    out = tmp_path / "plan.json"
    start = ",".join(f"{v:.3f}" for v in sc.start)
    rc = main(["plan", "--db", str(db), "--start", start, "-o", str(out), "--compare", "--return-to-start"])
    assert rc == 0
    doc = json.loads(out.read_text())
    assert sc.fruits[0].id not in doc["order"]
    assert len(doc["order"]) + len(doc["skipped"]) == 9
    assert doc["legs"][-1]["to"] == "start"
    assert doc["total_length"] > 0 and len(doc["leg_lengths"]) == len(doc["legs"])
    text = capsys.readouterr().out
    assert "scan_order" in text and "greedy" in text


def test_cli_plan_is_a_function_of_the_map(tmp_path):
    """Two `citrusmap plan` processes on one map write the same plan: the roadmap grows to a fixed
    number of milestones (`--roadmap`) from OMPL's fixed seed, not for a time that the machine's
    load turns into more or fewer. Each plan in its own process, as OMPL takes one seed a process.
    On this map two runs with `--roadmap-time 0.2` wrote different plans (measured 2026-12-25)."""
    import subprocess
    import sys

    sc = make_canopy(40, seed=3)  # two of its legs go round leaves on the roadmap
    db = tmp_path / "map.sqlite"
    _write_map(db, sc)
    start = ",".join(f"{v:.3f}" for v in sc.start)
    docs = []
    for k in range(2):
        out = tmp_path / f"plan{k}.json"
        subprocess.run([sys.executable, "-m", "pipeline.cli", "plan", "--db", str(db), "--start", start,
                        "-o", str(out), "--roadmap", "300"], check=True, capture_output=True)
        doc = json.loads(out.read_text())
        doc.pop("timings")
        docs.append(doc)
    assert any(len(leg["waypoints"]) > 2 for leg in docs[0]["legs"])  # the roadmap shapes some legs
    assert docs[0] == docs[1]


def test_cli_plan_skips_fruit_the_map_does_not_place(tmp_path, capsys):
    sc = make_canopy(6, seed=2)
    wide = sc.fruits[1].id
    db = tmp_path / "map.sqlite"
    _write_map(db, sc, wide={wide})
    start = ",".join(f"{v:.3f}" for v in sc.start)
    for extra, planned in (([], False), (["--max-sigma", "inf"], True)):
        out = tmp_path / f"plan{len(extra)}.json"
        assert main(["plan", "--db", str(db), "--start", start, "-o", str(out)] + extra) == 0
        doc = json.loads(out.read_text())
        skipped = {s[0] if isinstance(s, list) else s["id"]: s for s in doc["skipped"]}
        assert (wide in doc["order"] or (wide in skipped and "not placed" not in str(skipped[wide]))) == planned
        if not planned:
            assert wide not in doc["order"] and "not placed: σ 17.3 cm > 3.0 cm" in str(skipped[wide])
    assert "skipped " + wide + ": not placed" in capsys.readouterr().out
    assert main(["plan", "--db", str(db), "-o", str(tmp_path / "x.json"), "--max-sigma", "nan"]) == 2
    assert "--max-sigma nan: must be > 0" in capsys.readouterr().err


def test_cli_plan_bad_start_is_clean_error(tmp_path, capsys):
    db = tmp_path / "map.sqlite"
    _write_map(db, make_canopy(3, seed=1))
    rc = main(["plan", "--db", str(db), "--start", "1,2", "-o", str(tmp_path / "p.json")])
    assert rc == 2
    assert "--start" in capsys.readouterr().err
    assert main(["plan", "--db", str(tmp_path / "missing.sqlite"), "-o", str(tmp_path / "p.json")]) == 2
    # not finite, or so far off that the planner's grid would not fit in memory (a value in mm)
    for start, what in (("nan,0,1", "not finite"), ("inf,0,1", "not finite"),
                        ("1e9,0,1", "m from the fruit and canopy")):
        capsys.readouterr()
        assert main(["plan", "--db", str(db), "--start", start, "-o", str(tmp_path / "p.json")]) == 2
        assert what in capsys.readouterr().err
    assert not (tmp_path / "p.json").exists()


def test_cli_unwritable_outputs_are_clean_errors(tmp_path, capsys):
    db = tmp_path / "map.sqlite"
    _write_map(db, make_canopy(3, seed=1))
    assert main(["plan", "--db", str(db), "-o", str(tmp_path / "no" / "p.json")]) == 2
    assert "folder" in capsys.readouterr().err and not (tmp_path / "no").exists()


def test_cli_plan_says_when_the_stored_cloud_is_empty(tmp_path, capsys):
    sc = make_canopy(3, seed=1)
    db = tmp_path / "map.sqlite"
    _write_map(db, sc)
    with MapStore(db) as store:
        store.put_cloud("canopy", np.zeros((0, 3)))  # a scan whose dense stereo found nothing
    start = ",".join(f"{v:.3f}" for v in sc.start)
    assert main(["plan", "--db", str(db), "--start", start, "-o", str(tmp_path / "p.json")]) == 0
    assert "the stored 'canopy' cloud is empty" in capsys.readouterr().out
    assert main(["plan", "--db", str(db), "--start", start, "--cloud", "other", "-o", str(tmp_path / "q.json")]) == 0
    assert "no 'other' cloud stored" in capsys.readouterr().out


def test_cli_plan_reach_box(tmp_path, capsys):
    sc = make_canopy(10, seed=2)
    db = tmp_path / "map.sqlite"
    _write_map(db, sc)
    start = ",".join(f"{v:.3f}" for v in sc.start)
    z_cut = float(np.median([f.position[2] for f in sc.fruits]))
    below = {f.id for f in sc.fruits if f.position[2] <= z_cut}
    box = ",".join(str(v) for v in (-5, -5, -5, 5, 5, z_cut))
    out = tmp_path / "plan.json"
    assert main(["plan", "--db", str(db), "--start", start, "-o", str(out), "--reach-box", box]) == 0
    doc = json.loads(out.read_text())
    assert set(doc["order"]) <= below
    assert {s["id"] for s in doc["skipped"] if s["reason"] == "outside the reach box"} == \
        {f.id for f in sc.fruits} - below
    assert "outside the reach box" in capsys.readouterr().out
    assert main(["plan", "--db", str(db), "--start", start, "-o", str(out), "--reach-box", "0,0,0,1,1"]) == 2
    assert "--reach-box '0,0,0,1,1': expected six" in capsys.readouterr().err


def test_a_point_left_of_the_origin_is_taken_as_a_value():
    """argparse reads '-0.3,0,1' as an option; the CLI joins such number lists to their option."""
    from pipeline.cli import attach_negative_lists

    assert attach_negative_lists(["plan", "--start", "-0.3,0,1", "--drop", "-.5,-1,2", "-o", "p.json"]) == \
        ["plan", "--start=-0.3,0,1", "--drop=-.5,-1,2", "-o", "p.json"]
    for unchanged in (["simulate", "--seed", "-1"], ["plan", "--start=-1,2,3"], ["x", "--", "-1,2"],
                      ["plan", "--compare", "--start", "1,2,3"]):
        assert attach_negative_lists(unchanged) == unchanged
