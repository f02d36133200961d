"""``citrusmap export``: write the fruit map as fruits.csv (and PLY / JSON)."""
from __future__ import annotations

HELP = "export the fruit map to fruits.csv (id,x,y,z,sx,sy,sz,n_views,status), PLY and JSON"
DESCRIPTION = (
    "Write every fruit of the map in DB (world frame, metres; sx,sy,sz are 1-sigma uncertainties) "
    "as CSV per docs/session-format.md, optionally as a PLY point set coloured by status and as "
    "JSON with full covariances and view poses.")


def add_arguments(parser) -> None:
    parser.add_argument("--db", required=True, metavar="FILE", help="map file (SQLite)")
    parser.add_argument("--csv", required=True, metavar="FILE", help="fruits.csv to write ('-': standard output)")
    parser.add_argument("--ply", default=None, metavar="FILE", help="also write a PLY file ('-': standard output)")
    parser.add_argument("--json", default=None, metavar="FILE", help="also write a JSON file ('-': standard output)")
    parser.add_argument("--exclude-lost", action="store_true", help="leave out fruits marked lost")


def run(args) -> int:
    from pathlib import Path

    import sys

    from fusion.export import STDOUT, ExportError, check_output_path, write_fruits_csv, write_json, write_ply
    from fusion.store import MapStore, MapStoreError

    to_stdout = [flag for flag, value in (("--csv", args.csv), ("--ply", args.ply), ("--json", args.json))
                 if value == STDOUT]
    if len(to_stdout) > 1:
        raise ExportError(f"{' and '.join(to_stdout)} both ask for standard output; give one of them a file")
    for out in (args.csv, args.ply, args.json):  # all of them before any is written
        if out:
            check_output_path(out)
    if not Path(args.db).is_file():
        raise MapStoreError(f"{args.db}: map file not found")
    with MapStore(args.db, create=False) as store:
        fruits = store.fruits(include_picked=True, include_lost=not args.exclude_lost)
        views = store.views()
    written = [write_fruits_csv(args.csv, fruits)]
    if args.ply:
        written.append(write_ply(args.ply, fruits))
    if args.json:
        written.append(write_json(args.json, fruits, views))
    # with the data on standard output, the summary goes to standard error
    print(f"{len(fruits)} fruits from {len(views)} views → " + ", ".join(str(p) for p in written),
          file=sys.stderr if to_stdout else sys.stdout)
    return 0
