"""``citrusmap evaluate SESSION --db map.sqlite [--out DIR]``."""
from __future__ import annotations

from . import positive_number

HELP = "score a map against the session's ground_truth.csv: thesis-style tables and plots"
DESCRIPTION = (
    "Match the map's fruits to the session's true fruits (Hungarian on distance, gated), then "
    "write DIR/report.md (per-axis mean absolute error and standard deviation, mean percentage "
    "error in depth, map recall/precision, count error, share of errors within 3 sigma) and "
    "PNG plots (error vs distance, estimated vs actual, top view). Needs ground_truth.csv.")


def add_arguments(parser) -> None:
    parser.add_argument("session", help="session folder (with ground_truth.csv)")
    parser.add_argument("--db", required=True, help="map store (SQLite) to evaluate")
    parser.add_argument("--out", default="evaluation", help="folder for report.md and the plots")
    parser.add_argument("--gate", type=positive_number("metres"), default=0.045, help="matching gate, metres")
    parser.add_argument("--confirmed-only", action="store_true",
                        help="evaluate confirmed fruit only (default: confirmed and tentative)")


def _not_this_sessions_map(db, session, views) -> str | None:
    """Why the map at ``db``, whose views (``MapStore.views()``) are ``views``, is not a map of
    ``session`` (none of its views is one of the session's), or None: scores against another
    session's ground truth mean nothing."""
    import numpy as np

    # view ids repeat across sessions (v000, v001, …); a view is this session's when its pose is too
    poses = {v.id: np.asarray(v.world_T_left, float) for v in session.views}
    if not views or any(v.view_id in poses and np.allclose(v.reported_pose, poses[v.view_id], atol=1e-6)
                        for v in views):
        return None
    names = sorted({v.session for v in views})
    return (f"{db} holds no view of session {session.root} (its views are of session(s) "
            f"{', '.join(names)}); the scores compare a map with another scene's ground truth")


def run(args) -> int:
    import sys
    from pathlib import Path

    from ..evaluate import evaluate_session_map, open_inputs, report_markdown, write_plots

    statuses = ("confirmed",) if args.confirmed_only else ("confirmed", "tentative")
    with open_inputs(args.session, args.db) as (session, truth, store):  # one read-only open for both
        fruits = list(store.fruits())
        map_views = store.views()
    ev = evaluate_session_map(session, truth, fruits, args.gate, statuses)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plots = write_plots(ev, out, prefix="", truth=truth, fruits=[f for f in fruits if f.status in statuses])
    text = report_markdown(ev, title=f"Map evaluation: {Path(args.db).name} vs {session.root.name}", plots=plots)
    foreign = _not_this_sessions_map(args.db, session, map_views)
    if foreign:
        print(f"warning: {foreign}", file=sys.stderr)
        text = text.replace("\n", f"\n\n**Warning**: {foreign}\n", 1)
    (out / "report.md").write_text(text)
    s = ev.summary()
    print(f"matched {s['n_matched']} of {s['n_map']} map fruit to {s['n_truth']} true fruit; "
          f"count error {s['count_error']:+d}")
    if s["n_matched"]:
        print(f"mean depth error {s['depth_error_pct']:.3f} %, RMS 3D error {s['rms_3d_mm']:.2f} mm, "
              f"within 3σ {100 * s['within_3sigma_mahalanobis']:.1f} % (Mahalanobis)")
    print(f"wrote {out / 'report.md'}")
    return 0
