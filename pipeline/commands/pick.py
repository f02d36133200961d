"""``citrusmap pick``: mark fruits picked in the map."""
from __future__ import annotations

HELP = "mark fruit picked in the map (no longer planned; their empty place spawns no new fruit)"


def add_arguments(parser) -> None:
    parser.add_argument("fruit_ids", nargs="+", metavar="FRUIT_ID", help="fruit id(s) as in fruits.csv, e.g. F0007")
    parser.add_argument("--db", required=True, metavar="FILE", help="map file (SQLite)")


def run(args) -> int:
    from pathlib import Path

    from fusion.store import MapStore, MapStoreError

    if not Path(args.db).is_file():
        raise MapStoreError(f"{args.db}: map file not found")
    with MapStore(args.db, create=False) as store:
        known = store.fruit_status()
        unknown = [f for f in args.fruit_ids if f not in known]
        if unknown:
            raise MapStoreError(f"{args.db}: no fruit {', '.join(repr(u) for u in unknown)} in the map; nothing marked")
        ids = list(dict.fromkeys(args.fruit_ids))  # each once, in the order given
        newly = [fid for fid in ids if store.mark_picked(fid)]
    already = [fid for fid in ids if fid not in newly]
    if newly:
        print(f"{args.db}: marked picked " + ", ".join(newly))
    if already:
        print(f"{args.db}: already picked (unchanged) " + ", ".join(already))
    return 0
