"""Fruit outlines of the default blob → fruit step (``DetectorConfig.fit='arcs'``).

Each blob outline is cut into circular arcs (:mod:`pipeline.arcs`); one ellipse is grown from
each arc (:func:`_contour_detections`, Fitzgibbon's direct fit on the arc's share of the outline);
the fruit pixels no detection explains are searched once more (:func:`_residual_detections`, the
left-over pass); fruit are seeded at the specular highlights no detection explains
(:func:`_highlight_pass`, :mod:`pipeline.highlights`).  :func:`_detect_arcs` runs them in that
order on one cleaned mask.  The pixel-frame helpers (processing ↔ input pixels, an ellipse's
raster in its box) serve these steps, the region colour tests of :mod:`pipeline.detect` and the
verifier's features (:mod:`pipeline.verify`).

Split out of :mod:`pipeline.detect`, which keeps the configuration, the clean-up, the other two
fits and the detector's entry points; behaviour unchanged.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from . import kernels
from .ellipse import (ANGLE_BINS, ellipse_distance, fit_ellipse_direct,
                      inside_ellipse, ramanujan_perimeter)
from .highlights import HighlightConfig
from .observation import Detection

if TYPE_CHECKING:  # annotations only: pipeline.detect imports this module
    from .detect import DetectorConfig

# Boundary-pixel centres of a filled blob lie about half a pixel inside the true outline;
# measured on analytically rasterised ellipses (tests/test_detect.py), see docs/detection.md.
BOUNDARY_OFFSET_PX = 0.5


def _disc(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def _to_processing(uv, px_scale) -> np.ndarray:
    """(2,) input-image pixel → processing pixel (pixel centres at integer coordinates)."""
    return (np.asarray(uv, float) + 0.5) / np.asarray(px_scale, float) - 0.5


def _to_input(xy, px_scale) -> np.ndarray:
    """(..., 2) processing pixels → input-image pixels, the inverse of :func:`_to_processing`."""
    return (np.asarray(xy, float) + 0.5) * np.asarray(px_scale, float) - 0.5


def _processing_ellipse(det: Detection, px_scale) -> tuple[np.ndarray, np.ndarray]:
    """(centre (2,), semi-axes (2,)) of a detection in processing pixels (its raw centroid and
    axes were reported in input-image pixels)."""
    sx, sy = px_scale
    return _to_processing(det.raw_centroid, px_scale), np.asarray(det.semi_axes) / (0.5 * (sx + sy))


def _ellipse_roi(shape, centre, axes, angle):
    """(slices of the ellipse's bounding box in an image of ``shape``, its filled (h, w) uint8
    raster there), or (None, None) when it lies off the image.  Drawing in the box, not the whole
    image, keeps per-detection tests cheap."""
    if not np.all(np.isfinite(centre)):
        return None, None
    a = float(max(axes[0], axes[1])) + 1.0
    x0, y0 = max(0, int(np.floor(centre[0] - a))), max(0, int(np.floor(centre[1] - a)))
    x1, y1 = min(shape[1], int(np.ceil(centre[0] + a)) + 1), min(shape[0], int(np.ceil(centre[1] + a)) + 1)
    if x1 <= x0 or y1 <= y0:
        return None, None
    disc = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.ellipse(disc, (int(round(centre[0] - x0)), int(round(centre[1] - y0))),
                (max(1, int(round(axes[0]))), max(1, int(round(axes[1])))),
                float(np.degrees(angle)), 0, 360, 255, -1)
    return (slice(y0, y1), slice(x0, x1)), disc


def _whole_ellipse(pts, usable, radius_range, max_aspect: float):
    """The common case cheaply: a blob whose whole outline is one ellipse (one unoccluded fruit).

    Returns a one-element list of :class:`~pipeline.arcs.Arc`, or None when the outline touches
    the image border or deviates from its Fitzgibbon ellipse by more than pixel noise.
    """
    from .arcs import Arc

    if not usable.all():
        return None
    fit = fit_ellipse_direct(pts)
    if fit is None or fit[1][0] / fit[1][1] > max_aspect:
        return None
    if not radius_range[0] <= fit[1][1] <= fit[1][0] <= radius_range[1]:
        return None
    rms = float(np.sqrt(np.mean(ellipse_distance(pts, *fit) ** 2)))
    if rms > 0.35 + 0.015 * fit[1][0]:
        return None
    return [Arc(fit[0], float(np.sqrt(fit[1][0] * fit[1][1])), np.arange(len(pts)), 1.0, 1.0)]


def _merge_elongated(arcs, pts, max_aspect: float):
    """Merge arcs that are the two ends of one elongated fruit.

    A fruit seen side-on is an ellipse whose ends each look like a circular arc; two touching
    round fruit also give two arcs.  One ellipse through both arcs' points fits the first case
    to pixel noise and the second badly (its ends are too sharp), which is the test.
    """
    from .arcs import Arc

    merged = True
    while merged and len(arcs) > 1:
        merged = False
        for i in range(len(arcs)):
            for j in range(i + 1, len(arcs)):
                a, b = arcs[i], arcs[j]
                if np.hypot(*(a.centre - b.centre)) > a.radius + b.radius:
                    continue
                union = np.union1d(a.inliers, b.inliers)
                fit = fit_ellipse_direct(pts[union])
                if fit is None or fit[1][0] / fit[1][1] > max_aspect:
                    continue
                rms = float(np.sqrt(np.mean(ellipse_distance(pts[union], *fit) ** 2)))
                if rms <= 0.5 + 0.02 * fit[1][0]:
                    r = float(np.sqrt(fit[1][0] * fit[1][1]))
                    arcs[i] = Arc(fit[0], r, union, min(1.0, a.coverage + b.coverage), min(a.fill, b.fill))
                    del arcs[j]
                    merged = True
                    break
            if merged:
                break
    return arcs


def _contour_detections(pts, usable, mask, px_scale, radius_range, camera, undistort, config: DetectorConfig,
                        camera_name, whole_first: bool = True, min_coverage: float | None = None,
                        arcs=None, near_px=None) -> list[Detection]:
    """Detections from one ordered contour (M, 2) (processing pixels) whose ``usable`` points
    may be fruit silhouette: arcs, then one ellipse grown from each arc (with ``near_px``
    (u, v, r), only the arcs whose circle centre lies within r of (u, v), plus half their radius)."""
    from .arcs import extract_arcs

    sx, sy = px_scale
    k = 0.5 * (sx + sy)
    r_min, r_max = radius_range
    detections: list[Detection] = []
    if arcs is None and whole_first:
        arcs = _whole_ellipse(pts, usable, (r_min, r_max), config.max_aspect)
    if arcs is None:  # not one clean, whole fruit: look for the arcs
        arcs = extract_arcs(pts, usable, mask, (r_min, r_max),
                            min_coverage=config.arc_min_coverage if min_coverage is None else min_coverage,
                            min_fill=config.arc_min_fill)
        arcs = _merge_elongated(arcs, pts, config.max_aspect)
    if not arcs:
        return []
    # every contour point belongs to the arc whose circle it lies closest to (relative);
    # an arc then grows over its points with a tolerance loose enough for ellipses
    px, py = pts[:, 0].copy(), pts[:, 1].copy()  # contiguous columns, once for all arcs
    owner = kernels.nearest_circle(px, py, np.array([a.centre for a in arcs], float),
                                   np.array([a.radius for a in arcs], float))
    raw_all = _to_input(pts, px_scale)
    ideal_all = camera.undistort_pixels(raw_all) if undistort else raw_all
    for j, arc in enumerate(arcs):
        if near_px is not None and np.hypot(arc.centre[0] - near_px[0], arc.centre[1] - near_px[1]) > (
                near_px[2] + 0.5 * arc.radius):
            continue  # not the fruit looked for (its points still belong to it, above)
        circle_c, circle_r = kernels.kasa_circle(ideal_all[arc.inliers])
        if not np.isfinite(circle_r):
            continue
        rc = float(circle_r)
        centre, axes, angle = circle_c, np.array([rc, rc]), 0.0
        # grow from the arc's circle to the ellipse of the fruit: refit on the points of
        # this arc's share of the outline within 0.1 a of the current shape until the set
        # stops changing (elongated fruit need a few rounds to reach their ends), then
        # once more within 0.04 a
        own = ideal_all[usable & (owner == j)]
        # the owned points are rotated and fitted for every shape tried: their columns and their
        # float32 copy (what fitEllipseDirect takes) are made once
        own_x, own_y = own[:, 0].copy(), own[:, 1].copy()
        own32 = own.astype(np.float32)

        def refit(tol_frac, centre, axes, angle):
            """Fitzgibbon on the owned points near the current shape, or None."""
            sel, n_sel, coverage, _ = kernels.near_ellipse(
                own_x, own_y, centre[0], centre[1], np.cos(angle), np.sin(angle), axes[0], axes[1],
                max(1.2 * k, tol_frac * axes[0]), ANGLE_BINS, axes[0], axes[1])
            if n_sel < 8 or coverage < 0.4:
                return None, sel
            fit = fit_ellipse_direct(own32[sel])
            if fit is None:
                return None, sel
            c_e, a_e, _ = fit
            ok = (np.hypot(*(c_e - circle_c)) < 0.6 * rc and 0.6 * rc <= a_e[1] <= a_e[0] <= 2.0 * rc
                  and a_e[0] / a_e[1] <= config.max_aspect)
            return (fit if ok else None), sel

        whole = arc.coverage >= 1.0 and (fit := fit_ellipse_direct(own32)) is not None
        if whole:  # the whole outline is one ellipse (see _whole_ellipse): nothing to grow
            centre, axes, angle = fit
        prev = None
        for _ in range(0 if whole else 6):
            fit, sel = refit(0.1, centre, axes, angle)
            if fit is None:
                break
            centre, axes, angle = fit
            if prev is not None and np.array_equal(sel, prev):
                break  # converged
            prev = sel
        fit, _ = refit(0.04, centre, axes, angle)
        if fit is not None:
            centre, axes, angle = fit
        # the final shape's points: the residual on their distances, the visible share on the
        # outline moved out by the boundary offset
        grown = axes + BOUNDARY_OFFSET_PX * k
        keep, n_keep, visible, d = kernels.near_ellipse(
            own_x, own_y, centre[0], centre[1], np.cos(angle), np.sin(angle), axes[0], axes[1],
            max(1.2 * k, 0.04 * axes[0]), ANGLE_BINS, grown[0], grown[1])
        if n_keep < 5:
            continue
        ideal = own[keep]
        residual = float(np.sqrt(np.mean(d ** 2)))
        axes = grown
        if axes[0] / axes[1] > config.max_aspect or axes[0] < config.min_major_frac * r_min * k:
            continue
        quality = float(np.clip(visible * np.exp(-max(0.0, residual - 0.5 * k) / max(k, 0.05 * axes[1])), 0, 1))
        detections.append(Detection(
            centroid=centre, semi_axes=axes, angle=float(angle), perimeter=ramanujan_perimeter(*axes),
            area=float(arc.fill * np.pi * axes[0] * axes[1]), quality=quality, visible_fraction=visible,
            fit_residual=residual, raw_centroid=centre.copy(), boundary=ideal, camera=camera_name))
    if undistort and detections:  # the raw centroids, all of the contour's at once (point by point the same)
        raw = camera.project(camera.rays(np.array([d.centroid for d in detections])), distort=True)
        for det, raw_c in zip(detections, raw):
            det.raw_centroid = raw_c.copy()
    return detections


def _detect_arcs(image, mask, px_scale, radius_range, camera, config: DetectorConfig, camera_name, near_px=None):
    """The 'arcs' detector: every blob outline → circular arcs → one Detection per arc; then the
    fruit pixels no detection explains are searched once more (:func:`_residual_detections`),
    and fruit are seeded at the highlights of ``image`` no detection explains
    (:func:`_highlight_pass`).  With ``near_px`` (u, v, r) (processing pixels) only the fruit
    centred within r of (u, v) are wanted: other arcs are not grown, the second search runs only
    when none was found, and the highlight pass not at all."""
    r_min, r_max = radius_range
    area_lo = config.min_area_frac * np.pi * r_min ** 2
    area_hi = config.max_fruits_per_blob * np.pi * r_max ** 2
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    undistort = camera is not None and np.any(np.asarray(camera.D) != 0)
    detections: list[Detection] = []
    for cnt in contours:
        if len(cnt) < 12 or not area_lo <= cv2.contourArea(cnt) <= area_hi:
            continue
        pts = cnt.reshape(-1, 2).astype(float)
        usable = _off_border(pts, mask.shape)
        detections += _contour_detections(pts, usable, mask, px_scale, radius_range, camera, undistort, config,
                                          camera_name, near_px=near_px)
    wanted_found = near_px is not None and any(
        np.hypot(*(_processing_ellipse(d, px_scale)[0] - near_px[:2])) <= near_px[2] for d in detections)
    if config.residual_pass and detections and not wanted_found:
        detections += _residual_detections(mask, detections, px_scale, radius_range, camera, undistort, config,
                                           camera_name)
    if config.highlight_pass and near_px is None:
        detections = _highlight_pass(image, mask, contours, detections, px_scale, radius_range, camera, undistort,
                                     config, camera_name)
    return detections


def _dilated_at(image: np.ndarray, kernel: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """``cv2.dilate(image, kernel)[y, x] > 0`` at the points ``xy`` (N, 2) int only (a square
    kernel of odd size, anchored at its centre), dilating just their box: a contour's few
    hundred points cost much less than the whole image.  Exact: the box reaches the kernel's
    radius beyond every point, so no point's neighbourhood crosses its edge (the image's own
    edge is treated as cv2.dilate treats it)."""
    r = kernel.shape[0] // 2
    h, w = image.shape[:2]
    x0, y0 = max(0, int(xy[:, 0].min()) - r), max(0, int(xy[:, 1].min()) - r)
    x1, y1 = min(w, int(xy[:, 0].max()) + r + 1), min(h, int(xy[:, 1].max()) + r + 1)
    grown = cv2.dilate(np.ascontiguousarray(image[y0:y1, x0:x1]), kernel)
    return grown[xy[:, 1] - y0, xy[:, 0] - x0] > 0


_HELD_FRAC = 0.8  # a spot or a seeded centre this far inside a detection's ellipse is held by it


def _highlight_pass(image, mask, contours, detections, px_scale, radius_range, camera, undistort,
                    config: DetectorConfig, camera_name) -> list[Detection]:
    """``detections`` with the fruit that only their specular highlights show added, and the
    clump ellipses over them dropped (:mod:`pipeline.highlights`); ``contours`` are the mask's
    external contours."""
    from .arcs import Arc, disc_fill
    from .highlights import explained, highlight_offset, highlight_spots, seed_circle

    hc = config.highlights
    if not detections:
        return detections
    spots = highlight_spots(image, mask, hc)
    if len(spots) == 0:
        return detections
    ellipses = [_processing_ellipse(d, px_scale) for d in detections]
    centres = np.array([c for c, _ in ellipses])
    radii = np.array([float(np.sqrt(a[0] * a[1])) for _, a in ellipses])
    offset = highlight_offset(spots, list(zip(centres, radii, (d.quality for d in detections))), hc)
    if offset is None:
        return detections
    owned = explained(spots, offset, centres, radii, hc.explain_frac)  # (spots, detections)
    # an ellipse holding several spots lies over as many fruit (one highlight each), even when its
    # centre happens to fit one of them: its spots are loose, and it gives way to their fruit
    clump = np.zeros(len(detections), bool)
    if hc.clump_min_spots is not None:
        owners = owned.sum(axis=1)  # detections explaining each spot
        for k, (d, (c, a)) in enumerate(zip(detections, ellipses)):
            inside = inside_ellipse(spots, c, a, d.angle, _HELD_FRAC)
            held = spots[inside & (owners - owned[:, k] == 0)]  # not another detection's
            # two fruit's highlights lie ~2 fruit radii apart; the pieces of one that a leaf cuts lie close
            clump[k] = len(held) >= hc.clump_min_spots and np.max(
                np.hypot(*(held[:, None] - held[None]).transpose(2, 0, 1))) >= hc.clump_min_spread * np.sqrt(a[0] * a[1])
        owned[:, clump] = False
    lit, loose = owned.any(axis=0), spots[~owned.any(axis=1)]
    if not len(loose):
        return detections
    contours = [c for c in contours if len(c) >= 12]
    new, new_c, new_r = [], list(centres), list(radii)
    for k in np.flatnonzero(clump):
        new_c[k] = np.array([np.nan, np.nan])  # no seed inside it counts as a duplicate of it
    lit_c = [c for c, is_lit in zip(centres, lit) if is_lit]

    def room_for(cd, rd, separation):
        """Whether a seeded fruit (centre, radius) is no fruit already detected (no centre within
        ``separation`` × the larger radius) and holds no lit or seeded fruit's centre (within
        ``max_overlap`` × its radius: it would be too big)."""
        if np.any(np.hypot(*(np.array(new_c) - cd).T) < separation * np.maximum(rd, np.array(new_r))):
            return False
        others = lit_c + new_c[len(detections):]
        return not (others and np.any(np.hypot(*(np.array(others) - cd).T) < hc.max_overlap * rd))

    for s in loose:
        cnt = next((c for c in contours if cv2.pointPolygonTest(c, (float(s[0]), float(s[1])), False) >= 0), None)
        if cnt is None:
            continue
        pts = cnt.reshape(-1, 2).astype(float)
        usable = _off_border(pts, mask.shape)
        # fruit that touch hang at about one distance: no bigger than the blob's detected ones
        # allow (a clump's hull circle is the outline's best support otherwise)
        in_blob = [r for c, r, cl in zip(centres, radii, clump)
                   if not cl and cv2.pointPolygonTest(cnt, (float(c[0]), float(c[1])), False) >= 0]
        if not in_blob and clump.any():  # only the clump ellipse: touching fruit's spots are ~2 r apart
            ds = np.hypot(*(spots - s).T)
            ds = ds[ds > 1e-6]
            if len(ds):
                in_blob = [float(np.clip(0.5 * ds.min(), radius_range[0], radius_range[1]))]
        r_hi = min(radius_range[1], hc.max_size_ratio * max(in_blob)) if in_blob else radius_range[1]
        if r_hi < radius_range[0]:
            continue
        seed = seed_circle(s, offset, pts, usable, (radius_range[0], r_hi), hc)
        n_before = len(new)
        grown = []
        if seed is not None:
            c, r, inliers, coverage = seed
            fill = float(disc_fill(mask, c[None], np.array([r]))[0])
            if fill >= config.arc_min_fill:
                grown = _contour_detections(pts, usable, mask, px_scale, radius_range, camera, undistort, config,
                                            camera_name, whole_first=False, arcs=[Arc(c, r, inliers, coverage, fill)])
        for det in grown:
            cd, ad = _processing_ellipse(det, px_scale)
            rd = float(np.sqrt(ad[0] * ad[1]))
            if det.quality < hc.min_quality or not explained(s[None], offset, cd, rd, hc.explain_frac)[0, 0]:
                continue  # too poor a fit, or grown away from the fruit the highlight seeded
            if not room_for(cd, rd, 0.5):
                continue
            new.append(det)
            new_c.append(cd)
            new_r.append(rd)
        if len(new) == n_before and hc.spot_only_min_fill is not None and in_blob:
            # no outline to fit: the fruit its highlight alone shows, of its blob's fruit size
            spot_only = _spot_only_fruit(s, offset, float(np.median(in_blob)), mask, px_scale, camera, undistort,
                                         camera_name, hc)
            if spot_only is not None and room_for(*spot_only[1:], hc.spot_only_min_separation):
                det, cd, rd = spot_only
                new.append(det)
                new_c.append(cd)
                new_r.append(rd)
    if not new:
        return detections
    seeded = np.array(new_c[len(detections):])
    keep = []
    for d, (c, a), is_lit, cl in zip(detections, ellipses, lit, clump):
        if not is_lit and np.count_nonzero(inside_ellipse(seeded, c, a, d.angle, _HELD_FRAC)) >= (1 if cl else 2):
            continue  # one ellipse over fruit now found one by one
        keep.append(d)
    return keep + new


def _spot_only_fruit(spot, offset, r, mask, px_scale, camera, undistort, camera_name, hc: HighlightConfig):
    """(Detection, processing centre, radius) of the fruit of radius ``r`` (processing pixels) that
    a highlight ``spot`` (2,) puts at ``spot − offset · r``, when at least ``spot_only_min_fill`` of
    its disc is fruit in ``mask``, else None.  The detection has no boundary and
    ``visible_fraction`` 0: nothing of its outline was seen."""
    from .arcs import disc_fill

    c = np.asarray(spot, float) - np.asarray(offset, float) * r
    if float(disc_fill(mask, c[None], np.array([r]))[0]) < hc.spot_only_min_fill:
        return None
    k = 0.5 * (px_scale[0] + px_scale[1])
    raw_c = _to_input(c, px_scale)
    centre = camera.undistort_pixels(raw_c[None])[0] if undistort else raw_c.copy()
    a = r * k
    axes = np.array([a, a])
    det = Detection(centroid=centre, semi_axes=axes, angle=0.0, perimeter=ramanujan_perimeter(a, a),
                    area=float(np.pi * a * a), quality=hc.spot_only_quality, visible_fraction=0.0,
                    fit_residual=0.0, raw_centroid=raw_c, boundary=np.zeros((0, 2)), camera=camera_name)
    return det, c, r


def _off_border(pts: np.ndarray, shape) -> np.ndarray:
    """(M,) bool: contour points (M, 2) not on the image border (the border is no silhouette)."""
    h, w = shape[:2]
    return (pts[:, 0] > 0) & (pts[:, 1] > 0) & (pts[:, 0] < w - 1) & (pts[:, 1] < h - 1)


def _one_circle(pts, usable, mask, radius_range, config: DetectorConfig):
    """[Arc] when all usable points of a left-over region lie on one circle, else None.

    A fruit in the middle of a cluster shows its silhouette in short pieces between its
    neighbours; no single piece is long enough to be an arc of its own, but together they pin
    its circle.
    """
    from .arcs import CONTOUR_SPACING_PX, Arc, disc_fill

    idx = np.flatnonzero(usable)
    if len(idx) < 12:
        return None
    c, r = kernels.kasa_circle(np.ascontiguousarray(pts[idx], float))
    r = float(r)
    if not (np.isfinite(r) and radius_range[0] <= r <= radius_range[1]):
        return None
    d = np.abs(np.hypot(*(pts[idx] - c).T) - r)
    tol = max(1.2, 0.05 * r)
    if np.sqrt(np.mean(d ** 2)) > tol:
        return None
    coverage = min(1.0, len(idx) * CONTOUR_SPACING_PX / (2 * np.pi * r))
    fill = float(disc_fill(mask, c[None], np.array([r]))[0])
    if coverage < config.residual_min_coverage or fill < config.arc_min_fill:
        return None
    return [Arc(c, r, idx[d <= tol], coverage, fill)]


def _residual_detections(mask, detections, px_scale, radius_range, camera, undistort, config: DetectorConfig,
                         camera_name) -> list[Detection]:
    """Fruit inside a cluster whose outline arcs lost out to their neighbours'.

    A fruit in the middle of a cluster shows little of its silhouette on the cluster's outline,
    so its arc ranks low and is suppressed near the accepted ones.  Once the accepted fruit are
    drawn (their fitted ellipses), what is left of the blob is searched again: the left-over
    region's contour points on the blob's own outline are silhouette (usable), those along an
    accepted ellipse are occluder edges (not usable).
    """
    r_min = radius_range[0]
    explained = np.zeros_like(mask)
    for d in detections:
        c, axes = _processing_ellipse(d, px_scale)
        if not np.all(np.isfinite(c)):
            continue
        cv2.ellipse(explained, (int(round(c[0])), int(round(c[1]))),
                    (int(round(axes[0])) + 1, int(round(axes[1])) + 1), float(np.degrees(d.angle)), 0, 360, 255, -1)
    left_over = cv2.bitwise_and(mask, cv2.bitwise_not(explained))
    ro = max(1, int(round(config.residual_open_frac * r_min)))
    left_over = cv2.morphologyEx(left_over, cv2.MORPH_OPEN, _disc(ro))
    contours, _ = cv2.findContours(left_over, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    outline = cv2.subtract(mask, cv2.erode(mask, np.ones((3, 3), np.uint8)))  # the blob's own outline
    # the opening pulls the left-over contour up to ``ro`` px in from the outline
    near_disc = _disc(ro + 1)
    out: list[Detection] = []
    for cnt in contours:
        if len(cnt) < 12 or cv2.contourArea(cnt) < config.residual_min_area_frac * np.pi * r_min ** 2:
            continue
        pts = cnt.reshape(-1, 2).astype(float)
        usable = _dilated_at(outline, near_disc, cnt.reshape(-1, 2)) & _off_border(pts, mask.shape)
        for det in _contour_detections(pts, usable, mask, px_scale, radius_range, camera, undistort, config,
                                       camera_name, whole_first=False,
                                       min_coverage=config.residual_min_coverage,
                                       arcs=_one_circle(pts, usable, mask, radius_range, config)):
            # a second fit of a fruit already found (its ellipse drawn a little small) is not new
            if det.quality < config.residual_min_quality or any(
                    np.hypot(*(det.centroid - d.centroid)) < 0.6 * max(det.semi_axes[0], d.semi_axes[0])
                    for d in detections):
                continue
            # the new fruit must own a good part of its disc: left-over pixels, not its neighbours'
            roi, disc = _ellipse_roi(mask.shape, *_processing_ellipse(det, px_scale), det.angle)
            n_disc = 0 if roi is None else np.count_nonzero(disc)
            if n_disc == 0 or np.count_nonzero(cv2.bitwise_and(disc, left_over[roi])) < config.residual_min_own * n_disc:
                continue
            out.append(det)
    return out
