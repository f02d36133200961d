"""The map store: schema, clouds, exports, CLI, and a real SIGKILL during ingests."""
from __future__ import annotations

import os
import re
import signal
import sqlite3
import subprocess
import sys
import time

import numpy as np
import pytest

from fusion.export import CSV_HEADER, read_fruits_csv
from fusion.mapper import Mapper
from fusion.store import SCHEMA_VERSION, MapStore, MapStoreError
from fusion.synthetic import synthetic_scenario
from pipeline.cli import main


def _small_map(path, n_views=3):
    rig, centres, views = synthetic_scenario(seed=7, n_fruits=10, n_views=n_views)
    with MapStore(path) as store:
        mapper = Mapper(store, rig)
        for v, _, obs, _ in views:
            mapper.ingest(v, obs)
    return centres


def test_clouds_roundtrip_and_schema_checks(tmp_path):
    path = tmp_path / "m.sqlite"
    with MapStore(path) as store:
        assert store.get_cloud("leaves") is None
        pts = np.random.default_rng(0).normal(size=(100, 3))
        store.put_cloud("leaves", pts)
        got = store.get_cloud("leaves")
        assert got.dtype == np.float32 and got.shape == (100, 3)
        assert np.allclose(got, pts, atol=1e-6)
        store.put_cloud("leaves", pts[:5])
        assert store.get_cloud("leaves").shape == (5, 3)
    con = sqlite3.connect(path)
    con.execute("PRAGMA user_version=99")
    con.close()
    with pytest.raises(MapStoreError, match="newer"):
        MapStore(path)
    bad = tmp_path / "bad.sqlite"
    bad.write_text("not a database at all" * 100)
    with pytest.raises(MapStoreError, match="bad.sqlite"):
        MapStore(bad)


def _correlated(obs):
    """Stereo observations made to look like edge-disparity ones: the right column carries the
    left column's error plus the disparity's, correlated (``stereo_rho``)."""
    import dataclasses
    out = []
    for o in obs:
        if o.method == "stereo":
            s_left, s_d = o.stereo_sigma_px[0], o.stereo_sigma_px[1]
            s_right = float(np.hypot(s_left, s_d))
            o = dataclasses.replace(o, stereo_sigma_px=np.array([s_left, s_right, o.stereo_sigma_px[2]]),
                                    stereo_rho=s_left / s_right)
        out.append(o)
    return out


def test_column_correlation_is_stored_replayed_and_older_maps_migrate(tmp_path):
    rig, _, views = synthetic_scenario(seed=7, n_fruits=10, n_views=4)
    with MapStore(tmp_path / "one.sqlite") as store:
        mapper = Mapper(store, rig)
        for v, _, obs, _ in views:
            mapper.ingest(v, _correlated(obs))
        one_run = {f.id: f.position for f in store.fruits()}
        rhos = [r for (r,) in store.db.execute("SELECT stereo_rho FROM observations")]
    assert rhos and all(0.0 < r < 1.0 for r in rhos)
    path = tmp_path / "resumed.sqlite"
    with MapStore(path) as store:
        mapper = Mapper(store, rig)
        for v, _, obs, _ in views[:2]:
            mapper.ingest(v, _correlated(obs))
    with MapStore(path) as store:  # the reopened map replays the correlated factors, then goes on
        mapper = Mapper(store, rig)
        for v, _, obs, _ in views[2:]:
            mapper.ingest(v, _correlated(obs))
        resumed = {f.id: f.position for f in store.fruits()}
    assert resumed.keys() == one_run.keys()
    assert max(np.linalg.norm(resumed[k] - one_run[k]) for k in one_run) < 1e-9
    # a version-1 map (no stereo_rho column, independent columns; no reasons) and a version-2 map
    # (no reasons) open, migrate and replay
    for version, dropped in ((1, ("stereo_rho", "reason")), (2, ("reason",))):
        old = tmp_path / f"v{version}.sqlite"
        _small_map(old)
        with MapStore(old) as store:
            Mapper(store, rig).optimize_batch()
            before = {f.id: f.position for f in store.fruits()}
        con = sqlite3.connect(old)
        for column in dropped:
            con.execute(f"ALTER TABLE observations DROP COLUMN {column}")
        con.execute(f"PRAGMA user_version={version}")
        con.commit()
        con.close()
        with MapStore(old) as store:
            assert store.db.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == 3
            for column in dropped:
                assert {r[0] for r in store.db.execute(f"SELECT {column} FROM observations")} == {None}
            Mapper(store, rig).optimize_batch()  # replays the old observations, then re-solves them
            after = {f.id: f.position for f in store.fruits()}
        assert after.keys() == before.keys()
        assert max(np.linalg.norm(after[k] - before[k]) for k in before) < 1e-9


def test_export_and_cli(tmp_path, capsys):
    db = tmp_path / "m.sqlite"
    _small_map(db)
    csv_path, ply, js = tmp_path / "fruits.csv", tmp_path / "map.ply", tmp_path / "map.json"
    assert main(["export", "--db", str(db), "--csv", str(csv_path), "--ply", str(ply), "--json", str(js)]) == 0
    assert csv_path.read_text().splitlines()[0] == ",".join(CSV_HEADER)
    rows = read_fruits_csv(csv_path)
    assert len(rows) == 10 and all(r["status"] == "confirmed" and 0 < r["sx"] < 0.01 for r in rows)
    assert ply.read_text().startswith("ply\n") and "element vertex 10" in ply.read_text()
    assert main(["pick", rows[0]["id"], "--db", str(db)]) == 0
    assert main(["pick", "F9999", "--db", str(db)]) == 2
    assert "F9999" in capsys.readouterr().err
    with MapStore(db) as store:
        status = store.fruit_status()
        assert status[rows[0]["id"]] == "picked"
        assert len(store.fruits(include_picked=False)) == 9
    assert main(["export", "--db", str(tmp_path / "nope.sqlite"), "--csv", str(csv_path)]) == 2
    # '-' is standard output (the summary then goes to standard error), for one output at most
    capsys.readouterr()
    assert main(["export", "--db", str(db), "--csv", "-"]) == 0
    out, err = capsys.readouterr()
    assert out.splitlines()[0] == ",".join(CSV_HEADER) and len(out.splitlines()) == 11
    assert "10 fruits from" in err and "→ -" in err
    assert main(["export", "--db", str(db), "--csv", "-", "--json", "-"]) == 2
    assert "--csv and --json both ask for standard output" in capsys.readouterr().err


def test_output_closed_by_its_reader_is_no_error(tmp_path):
    """`citrusmap pick … | head -0`: the reader went away before the command printed; the fruit
    is still marked, and the command ends quietly with the shell's code for a closed pipe."""
    db = tmp_path / "m.sqlite"
    _small_map(db)
    with MapStore(db) as store:
        fid = store.fruits()[0].id
    child = subprocess.Popen([sys.executable, "-m", "pipeline", "pick", fid, "--db", str(db)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    child.stdout.close()  # before the child prints anything
    err = child.stderr.read().decode()
    assert child.wait(timeout=60) == 141 and err == ""
    with MapStore(db) as store:
        assert store.fruit_status()[fid] == "picked"


KILL_CHILD = r"""
import sys, time
from fusion.mapper import Mapper
from fusion.store import MapStore
from fusion.synthetic import synthetic_scenario
rig, _, views = synthetic_scenario(seed=9, n_fruits=20, n_views=12)
with MapStore(sys.argv[1]) as store:
    mapper = Mapper(store, rig)
    print("ready", flush=True)
    for v, _, obs, _ in views:
        r = mapper.ingest(v, obs, on_before_commit=lambda: time.sleep(float(sys.argv[2])))
        if not r.skipped:
            print("committed", v.id, flush=True)
"""


@pytest.mark.slow
def test_sigkill_during_ingest_keeps_committed_views(tmp_path):
    db = tmp_path / "killed.sqlite"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    rng = np.random.default_rng(0)
    committed: list[str] = []
    for attempt in range(3):
        child = subprocess.Popen([sys.executable, "-c", KILL_CHILD, str(db), "0.15"], stdout=subprocess.PIPE,
                                 text=True, env=env)
        assert child.stdout.readline().strip() == "ready"
        time.sleep(rng.uniform(0.2, 0.6))  # lands inside a transaction most of the time (0.15 s sleep in it)
        child.send_signal(signal.SIGKILL)
        out, _ = child.communicate()
        committed += [line.split()[1] for line in out.splitlines() if line.startswith("committed")]
        with MapStore(db) as store:
            stored = [v.view_id for v in store.views()]
            # Every view reported committed is there, at most one more (killed between COMMIT and print).
            assert stored[:len(committed)] == committed and len(stored) - len(committed) <= 1
            committed = stored
            n_obs = dict(store.db.execute("SELECT view_idx, COUNT(*) FROM observations GROUP BY view_idx"))
            assert all(n_obs.get(v.index, 0) == v.n_observations for v in store.views())
            Mapper(store)  # the graph rebuilds from what is stored
    # Finish the run and compare with an uninterrupted one.
    subprocess.run([sys.executable, "-c", KILL_CHILD, str(db), "0"], check=True, capture_output=True, env=env)
    clean = tmp_path / "clean.sqlite"
    subprocess.run([sys.executable, "-c", KILL_CHILD, str(clean), "0"], check=True, capture_output=True, env=env)
    with MapStore(db) as a, MapStore(clean) as b:
        fa = {f.id: f.position for f in a.fruits(include_lost=True)}
        fb = {f.id: f.position for f in b.fruits(include_lost=True)}
        assert fa.keys() == fb.keys() and len(a.views()) == len(b.views()) == 12
        assert max(np.linalg.norm(fa[k] - fb[k]) for k in fa) < 1e-3


def test_view_range_of_the_map_command():
    from pipeline.commands.map import parse_view_range
    from pipeline.errors import CitrusmapError

    assert parse_view_range(None, 8) == range(8)
    assert parse_view_range("2:4", 8) == range(2, 5) and parse_view_range("3", 8) == range(3, 4)
    assert parse_view_range(":2", 8) == range(0, 3) and parse_view_range("5:", 8) == range(5, 8)
    assert parse_view_range("6:99", 8) == range(6, 8)  # views still to come: what is there so far
    for text, says in (("5:2", "LAST (2) is before FIRST (5)"), ("8:9", "views 0..7"), ("8:", "views 0..7"), ("-1:2", "views 0..7"),
                       ("a:b", "expected FIRST:LAST")):
        with pytest.raises(CitrusmapError, match=re.escape(says)):
            parse_view_range(text, 8)


def test_files_that_are_not_maps_are_left_as_they_were(tmp_path):
    # an SQLite file of another program: refused, and its header (journal mode bytes 18–19) unchanged
    other = tmp_path / "other.sqlite"
    con = sqlite3.connect(other)
    con.execute("CREATE TABLE foo(a)")
    con.commit()
    con.close()
    before = other.read_bytes()
    with pytest.raises(MapStoreError, match="without a citrusmap schema"):
        MapStore(other)
    assert other.read_bytes() == before
    # commands that only read a map neither create one nor fill an empty file with a schema
    empty = tmp_path / "empty.sqlite"
    empty.touch()
    with pytest.raises(MapStoreError, match="empty file"):
        MapStore(empty, create=False)
    assert empty.stat().st_size == 0
    with pytest.raises(MapStoreError, match="not found"):
        MapStore(tmp_path / "absent.sqlite", create=False)
    assert not (tmp_path / "absent.sqlite").exists()
    assert main(["export", "--db", str(empty), "--csv", "-"]) == 2
    assert empty.stat().st_size == 0


@pytest.mark.parametrize("table", ["fruits", "clouds", "views"])
def test_a_map_without_one_of_its_tables_is_reported_damaged(tmp_path, table):
    db = tmp_path / "m.sqlite"
    _small_map(db)
    con = sqlite3.connect(db)
    con.execute(f"DROP TABLE {table}")
    con.commit()
    con.close()
    with pytest.raises(MapStoreError, match=f"damaged map file: table\\(s\\) {table} missing"):
        MapStore(db)
    assert main(["export", "--db", str(db), "--csv", "-"]) == 2


def test_picking_twice_keeps_the_first_pick_time(tmp_path, capsys):
    db = tmp_path / "m.sqlite"
    _small_map(db)
    with MapStore(db) as store:
        fid = sorted(store.fruit_status())[0]
        assert store.mark_picked(fid) is True
        first = store.db.execute("SELECT picked_at FROM fruits WHERE id=?", (fid,)).fetchone()[0]
        time.sleep(0.01)
        assert store.mark_picked(fid) is False
        assert store.db.execute("SELECT picked_at FROM fruits WHERE id=?", (fid,)).fetchone()[0] == first
    capsys.readouterr()
    assert main(["pick", fid, "--db", str(db)]) == 0
    assert "already picked (unchanged) " + fid in capsys.readouterr().out


def test_export_checks_every_output_before_writing_any(tmp_path):
    db = tmp_path / "m.sqlite"
    _small_map(db)
    old = tmp_path / "fruits.csv"
    old.write_text("kept\n")
    assert main(["export", "--db", str(db), "--csv", str(old), "--ply", str(tmp_path / "nodir" / "m.ply")]) == 2
    assert old.read_text() == "kept\n"


def test_a_changed_rig_for_a_mapped_session_is_refused(tmp_path):
    import dataclasses
    db = tmp_path / "m.sqlite"
    _small_map(db)
    rig, _, _ = synthetic_scenario(seed=7, n_fruits=10, n_views=3)
    K = rig.left.K.copy()
    K[0, 0] *= 1.2
    other = dataclasses.replace(rig, left=dataclasses.replace(rig.left, K=K))
    with MapStore(db) as store:
        before = {f.id: f.position for f in store.fruits()}
        with pytest.raises(MapStoreError, match="differs from the one the map holds"):
            Mapper(store, other)
        Mapper(store, rig)  # the same rig is fine
        assert {f.id: f.position for f in store.fruits()}.keys() == before.keys()
        assert all(np.array_equal(f.position, before[f.id]) for f in store.fruits())


def test_cloud_records_the_views_it_is_built_from(tmp_path):
    with MapStore(tmp_path / "m.sqlite") as store:
        assert store.cloud_views("canopy") is None
        store.put_cloud("canopy", np.zeros((3, 3)), views=[("s", "v001"), ("s", "v000")])
        assert store.cloud_views("canopy") == {("s", "v000"), ("s", "v001")}
        store.put_cloud("canopy", np.zeros((4, 3)))  # without views: the record stays as it was
        assert store.cloud_views("canopy") == {("s", "v000"), ("s", "v001")}


def test_two_writers_on_one_map_neither_fails_nor_duplicates(tmp_path):
    """Two mappers on one file (as two `citrusmap map` processes): the one whose state is stale
    reloads it and fuses its view on the other's map, and a view the other ingested is skipped."""
    rig, centres, views = synthetic_scenario(seed=7, n_fruits=10, n_views=5)
    db = tmp_path / "m.sqlite"
    with MapStore(db) as first_store, MapStore(db) as second_store:
        first, second = Mapper(first_store, rig), Mapper(second_store, rig)
        for v, _, obs, _ in views[:2]:
            first.ingest(v, obs)
        assert not second.ingest(views[2][0], views[2][2]).skipped  # stale: 2 views it has not seen
        assert second.ingest(views[0][0], views[0][2]).skipped
        assert not first.ingest(views[3][0], views[3][2]).skipped
        assert not second.ingest(views[4][0], views[4][2]).skipped
        ids = [v.view_id for v in first_store.views()]
    assert sorted(ids) == sorted(v.id for v, *_ in views) and len(ids) == len(set(ids)) == 5
    with MapStore(db) as store:
        assert len(store.fruits()) == 10


def test_a_commit_by_another_writer_while_fusing_is_caught_and_the_view_fused_again(tmp_path):
    rig, centres, views = synthetic_scenario(seed=7, n_fruits=10, n_views=3)
    db = tmp_path / "m.sqlite"
    with MapStore(db) as a_store, MapStore(db) as b_store:
        a, b = Mapper(a_store, rig), Mapper(b_store, rig)
        a.ingest(views[0][0], views[0][2])
        b_apply, b_sync = b._apply, b._sync_with_store
        armed, interfered, attempts = [], [], []

        def sync():  # b catches up with a's view 0, then starts fusing
            attempts.append(1)
            b_sync()
            armed.append(1)

        def apply_while_a_commits(*args, **kw):  # b has fused its view; a commits before b writes
            if armed and not interfered:
                interfered.append(a.ingest(views[1][0], views[1][2]))
            return b_apply(*args, **kw)

        b._sync_with_store, b._apply = sync, apply_while_a_commits
        r = b.ingest(views[2][0], views[2][2])
        assert not r.skipped and not interfered[0].skipped
        assert len(attempts) == 2  # the first attempt was caught under the write lock
    with MapStore(db) as store:
        assert [v.view_id for v in sorted(store.views(), key=lambda v: v.index)] == [v.id for v, *_ in views]


def test_a_map_nobody_may_write_is_read_but_not_written(tmp_path, monkeypatch, capsys):
    import fusion.store as store_mod

    db = tmp_path / "m.sqlite"
    _small_map(db)
    real_access = os.access
    monkeypatch.setattr(store_mod.os, "access",
                        lambda p, mode: False if mode == os.W_OK else real_access(p, mode))
    capsys.readouterr()
    assert main(["export", "--db", str(db), "--csv", "-"]) == 0  # read-only: opened as it stands
    assert len(capsys.readouterr().out.splitlines()) == 11
    assert not (tmp_path / "m.sqlite-wal").exists()
    assert main(["pick", "F0001", "--db", str(db)]) == 2
    assert "cannot write to the map" in capsys.readouterr().err
    monkeypatch.undo()
    with MapStore(db) as store:
        assert store.fruit_status()["F0001"] != "picked"


def test_an_interrupt_during_a_lazy_import_is_an_interrupt(monkeypatch, capsys, tmp_path):
    """Ctrl-C while open3d initialises surfaces as an ImportError raised while handling it."""
    import pipeline.commands.export as export_cmd

    def interrupted_import(args):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise ImportError("initialization failed")

    monkeypatch.setattr(export_cmd, "run", interrupted_import)
    assert main(["export", "--db", str(tmp_path / "m.sqlite"), "--csv", "-"]) == 130
    assert "interrupted" in capsys.readouterr().err

    def broken_import(args):
        raise ImportError("no module named open3d")

    monkeypatch.setattr(export_cmd, "run", broken_import)
    with pytest.raises(ImportError):
        main(["export", "--db", str(tmp_path / "m.sqlite"), "--csv", "-"])
