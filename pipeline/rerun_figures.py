"""Draw what a citrusmap ``.rrd`` recording holds, as PNGs (for docs, and where no viewer runs).

The figures are made from the recording itself (read back by :func:`pipeline.rerun_log.read_rows`, Rerun's own reader),
so they show exactly what the viewer shows: a camera image with its segmentation mask and
fitted ellipses, and the map (3σ ellipsoids coloured by status, fruit outlines, ids), the
truth, the canopy cloud, the camera poses and the plan with its order, in 3D and from above.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .frames import quaternion_to_matrix
from .rerun_log import read_rows

def latest_at(rows: list[tuple], view: int | None = None) -> dict:
    """Latest value of each component at ``view`` on the view timeline (None: the end); a Clear
    empties the entity."""
    state: dict = {}
    for v, _p, _rid, comps in rows:
        if view is not None and v > view:
            break
        if "Clear:is_recursive" in comps:
            state = {}
        state.update({k: c for k, c in comps.items() if k != "Clear:is_recursive"})
    return state


def _rgba(u32) -> tuple[float, float, float, float]:
    u = int(u32)
    return ((u >> 24) & 255) / 255, ((u >> 16) & 255) / 255, ((u >> 8) & 255) / 255, (u & 255) / 255


def _single(value):
    """Mono-components are stored as one-element lists."""
    return value[0] if isinstance(value, list) and len(value) == 1 else value


def camera_image(rows: dict, view_id: str, camera: str = "left") -> np.ndarray:
    """(H, W, 3) BGR image of a view with its mask and ellipses drawn as the viewer overlays them."""
    base = f"/world/rig/{view_id}/{camera}"
    # everything of a view is logged at the view's own time (and cleared at the next view's)
    t = rows[f"{base}/image"][0][0]
    img_state = latest_at(rows[f"{base}/image"], t)
    blob = np.array(_single(img_state["EncodedImage:blob"]), np.uint8)
    image = cv2.imdecode(blob, cv2.IMREAD_COLOR)
    if f"{base}/mask" in rows:
        m = latest_at(rows[f"{base}/mask"], t)
        if "SegmentationImage:buffer" in m:
            fmt = _single(m["SegmentationImage:format"])
            mask = np.array(_single(m["SegmentationImage:buffer"]), np.uint8).reshape(fmt["height"], fmt["width"])
            overlay = image.copy()
            overlay[mask > 0] = (0, 120, 255)  # the AnnotationContext's fruit colour (BGR)
            image = cv2.addWeighted(overlay, 0.45, image, 0.55, 0)
    if f"{base}/ellipses" in rows:
        e = latest_at(rows[f"{base}/ellipses"], t)
        strips = e.get("LineStrips2D:strips", [])
        colors = e.get("LineStrips2D:colors", [0xFFFFFFFF] * len(strips))
        labels = e.get("LineStrips2D:labels", [""] * len(strips))
        for k, s in enumerate(strips):
            r, g, b, _ = _rgba(colors[k] if k < len(colors) else colors[-1])
            pts = np.round(np.array(s)).astype(np.int32)
            cv2.polylines(image, [pts], False, (int(b * 255), int(g * 255), int(r * 255)), 2, cv2.LINE_AA)
            if k < len(labels) and labels[k]:
                p = pts.min(axis=0)
                cv2.putText(image, labels[k].replace("·", " "), (int(p[0]), max(10, int(p[1]) - 3)),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return image


def draw_view_png(rrd: str | Path, view_id: str, out_png: str | Path, rows: dict | None = None) -> Path:
    """Left and right camera images of one view side by side, as logged."""
    rows = rows or read_rows(rrd)
    panels = [camera_image(rows, view_id, "left")]
    if f"/world/rig/{view_id}/right/image" in rows:
        panels.append(camera_image(rows, view_id, "right"))
    pad = np.full((panels[0].shape[0], 8, 3), 255, np.uint8)
    canvas = panels[0] if len(panels) == 1 else np.hstack([panels[0], pad, panels[1]])
    for k, name in enumerate(["left", "right"][:len(panels)]):
        cv2.putText(canvas, f"world/rig/{view_id}/{name}", (8 + k * (panels[0].shape[1] + 8), 18),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out_png), canvas)
    return out_png


def _ellipsoids(state: dict):
    c = np.array(state.get("Ellipsoids3D:centers", []), float).reshape(-1, 3)
    n = len(c)
    if "Ellipsoids3D:half_sizes" in state:
        h = np.array(state["Ellipsoids3D:half_sizes"], float).reshape(-1, 3)
    else:
        h = np.repeat(np.array(state.get("Ellipsoids3D:radii", [0.04]), float).reshape(-1, 1), 3, axis=1)
    if len(h) == 1 and n > 1:
        h = np.repeat(h, n, axis=0)
    q = np.array(state.get("Ellipsoids3D:quaternions", [[0, 0, 0, 1]] * n), float).reshape(-1, 4)
    colors = state.get("Ellipsoids3D:colors", [0xFFFFFFFF] * n)
    colors = [_rgba(colors[k] if k < len(colors) else colors[-1]) for k in range(n)]
    labels = state.get("Ellipsoids3D:labels", [""] * n)
    return c, h, q, colors, labels


def draw_map_png(rrd: str | Path, out_png: str | Path, view: int | None = None, rows: dict | None = None,
                 title: str = "") -> Path:
    """The map as logged at ``view`` (None: the end): 3D view and top view side by side."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = rows or read_rows(rrd)
    get = lambda e: latest_at(rows[e], view) if e in rows else {}  # noqa: E731
    fruits, outlines, truth = get("/world/map/fruits"), get("/world/map/outlines"), get("/world/truth/fruits")
    canopy, path, order, picked = get("/world/canopy"), get("/world/plan/path"), get("/world/plan/order"), \
        get("/world/map/picked")
    cams = []
    for e, r in rows.items():
        if e.count("/") == 3 and e.startswith("/world/rig/"):
            st = latest_at(r, view)
            if "Transform3D:translation" in st:
                cams.append((e.rsplit("/", 1)[1], np.array(_single(st["Transform3D:translation"])),
                             np.array(_single(st["Transform3D:mat3x3"])).reshape(3, 3, order="F")))

    fig = plt.figure(figsize=(13, 5.6), dpi=110)
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    pts = np.array(canopy.get("Points3D:positions", []), float).reshape(-1, 3)
    if len(pts):
        sub = pts[np.random.default_rng(0).choice(len(pts), min(len(pts), 6000), replace=False)]
        ax3.scatter(*sub.T, s=0.3, c="tab:green", alpha=0.25, depthshade=False)
        ax2.scatter(sub[:, 0], sub[:, 1], s=0.3, c="tab:green", alpha=0.15)
    tc, th, _, _, tl = _ellipsoids(truth)
    ax2.scatter(tc[:, 0], tc[:, 1], s=90, facecolors="none", edgecolors="k", lw=0.7, label="truth")
    c, h, q, colors, labels = _ellipsoids(fruits)
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 14), np.linspace(0, np.pi, 8))
    sphere = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)], axis=-1)
    oc, oh, _, ocol, _ = _ellipsoids(outlines)
    for k in range(len(c)):
        R = quaternion_to_matrix([q[k, 3], *q[k, :3]])
        surf = (sphere * h[k]) @ R.T + c[k]
        ax3.plot_surface(surf[..., 0], surf[..., 1], surf[..., 2], color=colors[k][:3], alpha=0.9, lw=0)
        if k < len(oc):  # the fruit's size, as the viewer's wireframe outline
            r = oh[k, 0]
            ax3.plot_wireframe(*(sphere * r + oc[k]).transpose(2, 0, 1), color=colors[k][:3], lw=0.3, alpha=0.5)
        cov2 = (R @ np.diag(h[k] ** 2) @ R.T)[:2, :2]
        w, vec = np.linalg.eigh(cov2)
        from matplotlib.patches import Circle, Ellipse
        ax2.add_patch(Ellipse(c[k, :2], 2 * np.sqrt(max(w[1], 0)), 2 * np.sqrt(max(w[0], 0)),
                              angle=np.degrees(np.arctan2(vec[1, 1], vec[0, 1])), color=colors[k][:3], alpha=0.8))
        if k < len(oc):
            ax2.add_patch(Circle(oc[k, :2], oh[k, 0], fill=False, color=colors[k][:3], lw=0.8))
        ax2.annotate(labels[k], c[k, :2], fontsize=5.5, xytext=(3, 3), textcoords="offset points")
    pk = np.array(picked.get("Points3D:positions", []), float).reshape(-1, 3)
    if len(pk):
        ax2.scatter(pk[:, 0], pk[:, 1], marker="x", c="grey", s=20, label="picked")
        ax3.scatter(*pk.T, marker="x", c="grey", s=15)
    for strip in path.get("LineStrips3D:strips", []):
        s = np.array(strip, float)
        ax3.plot(*s.T, color="tab:blue", lw=1.0)
        ax2.plot(s[:, 0], s[:, 1], color="tab:blue", lw=0.8)
    box = get("/world/plan/reach_box")
    if "Boxes3D:centers" in box:  # the arm's reach: its outline from above, its edges in 3D
        centre, half = np.array(_single(box["Boxes3D:centers"]), float), np.array(_single(box["Boxes3D:half_sizes"]), float)
        lo_b, hi_b = centre - half, centre + half
        from matplotlib.patches import Rectangle
        ax2.add_patch(Rectangle(lo_b[:2], *(hi_b - lo_b)[:2], fill=False, ls="--", color="0.4", lw=0.9))
        corners = np.array([[x, y, z] for x in (lo_b[0], hi_b[0]) for y in (lo_b[1], hi_b[1]) for z in (lo_b[2], hi_b[2])])
        for i in range(8):
            for j in range(i + 1, 8):
                if np.count_nonzero(corners[i] != corners[j]) == 1:
                    ax3.plot(*corners[[i, j]].T, color="0.4", ls="--", lw=0.6)
    op = np.array(order.get("Points3D:positions", []), float).reshape(-1, 3)
    for k, lab in enumerate(order.get("Points3D:labels", [])[:len(op)]):
        ax2.annotate(lab.split()[0], op[k, :2], fontsize=6, color="tab:blue", xytext=(-8, -9),
                     textcoords="offset points")
    for name, t, R in cams:
        ax3.scatter(*t, marker="^", c="k", s=12)
        ax3.plot(*np.array([t, t + 0.12 * R[:, 2]]).T, color="k", lw=0.6)
        ax2.plot(*np.array([t[:2], t[:2] + 0.12 * R[:2, 2]]).T, color="k", lw=0.6)
        ax2.plot(*t[:2], "k^", ms=3)
    from matplotlib.lines import Line2D
    status = {"tentative": (1, 0.82, 0.16), "confirmed": (0.16, 0.78, 0.27), "lost": (0.86, 0.16, 0.16)}
    handles = [Line2D([], [], marker="o", ls="", color=col, label=f"map: {st}") for st, col in status.items()]
    handles += [Line2D([], [], marker="o", ls="", mfc="none", color="k", label="truth"),
                Line2D([], [], color="tab:blue", label="plan"), Line2D([], [], marker="^", ls="", color="k",
                                                                     label="cameras")]
    if "Boxes3D:centers" in box:
        handles.append(Line2D([], [], color="0.4", ls="--", label="reach box"))
    ax2.legend(handles=handles, fontsize=7, loc="upper right")
    ax2.set_aspect("equal")
    ax2.set_xlabel("x (m)")
    ax2.set_ylabel("y (m)")
    ax2.set_title("top view (3σ ellipses filled, fruit size as circles)", fontsize=9)
    ax3.set_xlabel("x (m)")
    ax3.set_ylabel("y (m)")
    ax3.set_zlabel("z (m)")
    if len(c):
        lo, hi = np.vstack([c, *(t[None] for _, t, _ in cams)]).min(0), np.vstack([c, *(t[None] for _, t, _ in cams)]).max(0)
        mid, span = (lo + hi) / 2, (hi - lo).max() / 2 + 0.1
        ax3.set_xlim(mid[0] - span, mid[0] + span)
        ax3.set_ylim(mid[1] - span, mid[1] + span)
        ax3.set_zlim(mid[2] - span, mid[2] + span)
        ax2.set_xlim(lo[0] - 0.15, hi[0] + 0.15)
        ax2.set_ylim(lo[1] - 0.1, hi[1] + 0.15)
    ax3.view_init(elev=18, azim=-120)
    ax3.set_title("world: map 3σ ellipsoids, canopy, cameras, plan", fontsize=9)
    fig.suptitle(title or f"{Path(rrd).name}: {len(c)} map fruit"
                 + (f" at view {view}" if view is not None else " at the end"))
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png)
    plt.close(fig)
    return out_png


def write_doc_figures(out_dir: str | Path, docs_dir: str | Path, view_id: str = "v003",
                      scan_view: int | None = None) -> list[Path]:
    """The docs' pictures from a finished demo folder: ``rerun-view.png``, ``rerun-map-scan.png``,
    ``rerun-map-end.png`` (from ``demo.rrd``) and copies of the report plots ``report-*.png``.

    ``scan_view``: index on the ``view`` timeline of the scan's last view (default: the number of
    views in the session's ``simulation.yaml`` scenario minus one).
    """
    import shutil

    out_dir, docs_dir = Path(out_dir), Path(docs_dir)
    rrd = out_dir / "demo.rrd"
    rows = read_rows(rrd)
    if scan_view is None:
        from .sim.writer import scenario_of_session
        scan_view = len(scenario_of_session(out_dir / "session").view_ids) - 1
    written = [draw_view_png(rrd, view_id, docs_dir / "rerun-view.png", rows=rows),
               draw_map_png(rrd, docs_dir / "rerun-map-scan.png", view=scan_view, rows=rows,
                            title="map after the scan"),
               draw_map_png(rrd, docs_dir / "rerun-map-end.png", rows=rows, title="map at the end of picking")]
    for png in sorted(out_dir.glob("report-*.png")):
        written.append(Path(shutil.copy(png, docs_dir / png.name)))
    return written
