"""`citrusmap evaluate` opens the map once, read-only, and still flags another session's map."""
from __future__ import annotations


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
