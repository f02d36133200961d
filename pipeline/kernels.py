"""Compiled inner loops of the detector's outline steps (:mod:`pipeline.arcs`,
:mod:`pipeline.outlines`), by Numba.

The arcs' hypotheses are a few hundred circles against a few hundred contour points per blob,
and each arc's ellipse is grown by a few refits over its points.  As NumPy array expressions
each step is cheap arithmetic behind a per-call overhead of a few microseconds, and some forty
such calls per blob made these steps half of a stereo pair's time (docs/benchmarks.md).  These loops do the same IEEE operations in the same order, element
by element, so their results are bitwise those of the array code they replace: float32 where it
was float32, no fused multiply-add (Numba contracts nothing without ``fastmath``), and the one
sum whose order would differ — the normal equations' ``weights @ features`` — left to NumPy.

Compiled on first use and cached beside the module (``cache=True``; Numba falls back to a
per-user cache directory when this folder is read-only).
"""
from __future__ import annotations

import numpy as np
from numba import njit

# error_model='numpy': a division by zero gives inf or NaN, as in the array code, not an exception
_jit = njit(cache=True, error_model="numpy", nogil=True)


@_jit
def circles_through(ax, ay, bx, by, cx, cy):
    """Centres (H, 2) and radii (H,) of the circles through (a, b, c); NaN where collinear."""
    n = len(ax)
    centres = np.empty((n, 2))
    radii = np.empty(n)
    for i in range(n):
        d = 2.0 * (ax[i] * (by[i] - cy[i]) + bx[i] * (cy[i] - ay[i]) + cx[i] * (ay[i] - by[i]))
        a2 = ax[i] * ax[i] + ay[i] * ay[i]
        b2 = bx[i] * bx[i] + by[i] * by[i]
        c2 = cx[i] * cx[i] + cy[i] * cy[i]
        if abs(d) < 1e-9:
            centres[i, 0] = centres[i, 1] = radii[i] = np.nan
            continue
        ux = (a2 * (by[i] - cy[i]) + b2 * (cy[i] - ay[i]) + c2 * (ay[i] - by[i])) / d
        uy = (a2 * (cx[i] - bx[i]) + b2 * (ax[i] - cx[i]) + c2 * (bx[i] - ax[i])) / d
        centres[i, 0], centres[i, 1] = ux, uy
        radii[i] = np.hypot(ax[i] - ux, ay[i] - uy)
    return centres, radii


@_jit
def inlier_matrix(x32, y32, usable, centres, radii, tol_min_px, tol_frac, loose):
    """(H, M) bool: point m usable and within the tolerance ring of circle h.  Squared distances
    in float32 against the ring's squared bounds rounded to float32, as the array code did."""
    n_h, n_m = len(radii), len(x32)
    inl = np.zeros((n_h, n_m), np.bool_)
    for h in range(n_h):
        cx, cy = np.float32(centres[h, 0]), np.float32(centres[h, 1])
        tol = max(tol_min_px, tol_frac * radii[h]) * loose
        lo = np.float32(max(radii[h] - tol, 0.0) ** 2)
        hi = np.float32((radii[h] + tol) ** 2)
        for m in range(n_m):
            if usable[m]:
                dx = x32[m] - cx
                dy = y32[m] - cy
                d2 = dx * dx + dy * dy
                inl[h, m] = d2 >= lo and d2 <= hi
    return inl


@_jit
def solve_circles(s, mx, my):
    """Kåsa circles from the sums ``s`` (H, 9) of :func:`pipeline.arcs.circle_features` over each
    hypothesis' points, by cofactors of the 3 × 3 normal equations; centres shifted back by the
    points' mean (mx, my).  NaN where fewer than 3 points or degenerate."""
    n_h = len(s)
    centres = np.empty((n_h, 2))
    radii = np.empty(n_h)
    for h in range(n_h):
        a, b, c, d, e, n = s[h, 0], s[h, 1], s[h, 2], s[h, 3], s[h, 4], s[h, 5]
        r0, r1, r2 = -s[h, 6], -s[h, 7], -s[h, 8]
        c00, c01, c02 = d * n - e * e, c * e - b * n, b * e - c * d
        c11, c12, c22 = a * n - c * c, b * c - a * e, a * d - b * b
        det = a * c00 + b * c01 + c * c02
        inv = 1.0 / det if (n >= 3 and abs(det) > 1e-9) else np.nan
        D = (c00 * r0 + c01 * r1 + c02 * r2) * inv
        E = (c01 * r0 + c11 * r1 + c12 * r2) * inv
        F = (c02 * r0 + c12 * r1 + c22 * r2) * inv
        cx, cy = -D / 2, -E / 2
        radii[h] = np.sqrt(cx ** 2 + cy ** 2 - F)
        centres[h, 0], centres[h, 1] = cx + mx, cy + my
    return centres, radii


@_jit
def disc_fill(mask, centres, radii, ring_x, ring_y):
    """(H,) share of the ring samples of each disc that lie on non-zero ``mask`` pixels, of those
    inside the image."""
    h_img, w_img = mask.shape
    out = np.empty(len(radii))
    for h in range(len(radii)):
        n_in = 0
        n_hit = 0
        for k in range(len(ring_x)):
            px = centres[h, 0] + radii[h] * ring_x[k]
            py = centres[h, 1] + radii[h] * ring_y[k]
            if px >= 0 and px <= w_img - 1 and py >= 0 and py <= h_img - 1:
                n_in += 1
                if mask[int(np.rint(py)), int(np.rint(px))] > 0:
                    n_hit += 1
        out[h] = n_hit / max(n_in, 1)
    return out


@_jit
def select_circles(inl, centres, radii, expected, min_coverage, max_fruits):
    """The arcs' sequential selection: indices of the accepted circles, in order of acceptance.

    Repeatedly takes the hypothesis with the largest share of its expected outline among points
    no accepted circle explains yet, while that share reaches ``min_coverage``; then drops the
    hypotheses centred near it or smaller and inside it.
    """
    n_h, n_m = inl.shape
    explained = np.zeros(n_m, np.bool_)
    alive = np.ones(n_h, np.bool_)
    chosen = np.empty(min(n_h, max_fruits), np.int64)
    n_chosen = 0
    while n_chosen < max_fruits:
        best, best_score = -1, -np.inf
        for h in range(n_h):
            if not alive[h]:
                score = -1.0
            else:
                count = 0
                for m in range(n_m):
                    if inl[h, m] and not explained[m]:
                        count += 1
                score = count / expected[h]
            if score > best_score:  # the first of equal maxima, as np.argmax
                best, best_score = h, score
        if best < 0 or not alive.any() or best_score < min_coverage:
            break
        chosen[n_chosen] = best
        n_chosen += 1
        for m in range(n_m):
            explained[m] = explained[m] or inl[best, m]
        for h in range(n_h):
            dist = np.hypot(centres[h, 0] - centres[best, 0], centres[h, 1] - centres[best, 1])
            near = dist < 0.6 * max(radii[h], radii[best])
            inside = dist < 0.9 * radii[best] and radii[h] < radii[best]
            if near or inside:
                alive[h] = False
        alive[best] = False
    return chosen[:n_chosen]


@_jit
def near_ellipse(x, y, cx, cy, cos_a, sin_a, a0, a1, tol_px, n_bins, cover_a0, cover_a1):
    """The points (x, y) (N,) within ``tol_px`` of the ellipse (centre (cx, cy), major axis at
    the angle whose cosine and sine are given, semi-axes a0 ≥ a1), by the radial distance of
    :func:`pipeline.ellipse.frame_distance`, and the share of the ``n_bins`` bins of the ellipse
    parameter that they reach (:func:`pipeline.ellipse.frame_coverage`), that parameter taken on
    the semi-axes (cover_a0, cover_a1).

    Returns (selected (N,) bool, how many, their coverage in [0, 1], their distances (n,))."""
    n = len(x)
    sel = np.zeros(n, np.bool_)
    dist = np.empty(n)
    hit = np.zeros(n_bins, np.bool_)
    count = 0
    for i in range(n):
        px, py = x[i] - cx, y[i] - cy
        u = px * cos_a + py * sin_a
        v = -px * sin_a + py * cos_a
        rho = np.sqrt((u / a0) ** 2 + (v / a1) ** 2)
        r_on = np.hypot(u, v) / rho if rho > 1e-9 else a1
        d = (rho - 1.0) * r_on
        if abs(d) <= tol_px:
            sel[i] = True
            dist[count] = d
            count += 1
            t = np.arctan2(v / cover_a1, u / cover_a0)
            hit[int(np.floor((t + np.pi) / (2 * np.pi) * n_bins)) % n_bins] = True
    return sel, count, np.count_nonzero(hit) / n_bins, dist[:count]


@_jit
def circle_features(x, y):
    """(mean x, mean y, (N, 9) features) of :func:`pipeline.arcs.circle_features` for the points
    (x, y) (N,): coordinates centred on their mean, the mean summed in order as NumPy's reduction
    over the first axis."""
    n = len(x)
    mx, my = 0.0, 0.0
    for i in range(n):
        mx += x[i]
        my += y[i]
    mx, my = mx / n, my / n
    feats = np.empty((n, 9))
    for i in range(n):
        u, v = x[i] - mx, y[i] - my
        z = u * u + v * v
        feats[i, 0], feats[i, 1], feats[i, 2] = u * u, u * v, u
        feats[i, 3], feats[i, 4], feats[i, 5] = v * v, v, 1.0
        feats[i, 6], feats[i, 7], feats[i, 8] = u * z, v * z, z
    return mx, my, feats


@_jit
def kasa_circle(points):
    """:func:`pipeline.arcs.refine_circles` of all of ``points`` (N, 2): (centre (2,), radius),
    NaN when degenerate.  The mean summed in order, as NumPy's reduction over the first axis; the
    sums by BLAS, as NumPy's matrix product."""
    mx, my, feats = circle_features(points[:, 0].copy(), points[:, 1].copy())
    centres, radii = solve_circles(np.ones((1, len(points))) @ feats, mx, my)
    return centres[0], radii[0]


@_jit
def arc_circles(contour, usable, mask, r_lo, r_hi, spacing, spans, stride, tol_min_px, tol_frac, min_fill,
                min_coverage, max_fruits, ring_x, ring_y):
    """The circles of a (thinned) blob outline, steps 1–3 of :func:`pipeline.arcs.extract_arcs`.

    Hypotheses through contour points ``stride`` apart and their neighbours at each arc span (a
    share of the blob's size), kept within 0.7–1.3 of the radius range; two Kåsa refinements on
    their loose, then normal inlier rings, kept within the radius range; kept if their disc is
    at least ``min_fill`` fruit pixels; then the sequential selection (:func:`select_circles`).

    Returns (centres (H, 2), radii (H,), fill (H,), indices of the accepted circles among them).
    """
    n_m = len(contour)
    x, y = contour[:, 0].copy(), contour[:, 1].copy()
    # shoelace area with the columns shifted by one (np.roll(·, 1))
    y_prev, x_prev = np.empty(n_m), np.empty(n_m)
    y_prev[0], x_prev[0] = y[n_m - 1], x[n_m - 1]
    y_prev[1:], x_prev[1:] = y[:n_m - 1], x[:n_m - 1]
    area = 0.5 * abs(np.dot(x, y_prev) - np.dot(y, x_prev))
    size = max(np.sqrt(area / np.pi), 3.0)
    starts = np.arange(0, n_m, stride)
    n_s = len(starts)
    p1 = np.empty((len(spans) * n_s, 2))
    p2 = np.empty((len(spans) * n_s, 2))
    p3 = np.empty((len(spans) * n_s, 2))
    for j in range(len(spans)):
        k = min(max(int(np.rint(spans[j] * size / spacing)), 2), n_m // 3)  # round half to even
        for i in range(n_s):
            p1[j * n_s + i] = contour[(starts[i] - k) % n_m]
            p2[j * n_s + i] = contour[starts[i]]
            p3[j * n_s + i] = contour[(starts[i] + k) % n_m]
    centres, radii = circles_through(p1[:, 0].copy(), p1[:, 1].copy(), p2[:, 0].copy(), p2[:, 1].copy(),
                                     p3[:, 0].copy(), p3[:, 1].copy())
    keep = np.isfinite(radii) & (radii >= 0.7 * r_lo) & (radii <= 1.3 * r_hi)
    centres, radii = centres[keep], radii[keep]
    empty = (np.empty((0, 2)), np.empty(0), np.empty(0), np.empty(0, np.int64))
    if len(radii) == 0:
        return empty
    x32, y32 = x.astype(np.float32), y.astype(np.float32)
    mx, my, feats = circle_features(x, y)
    for loose in (2.0, 1.0):
        weights = inlier_matrix(x32, y32, usable, centres, radii, tol_min_px, tol_frac, loose).astype(np.float64)
        centres, radii = solve_circles(weights @ feats, mx, my)  # BLAS, as NumPy's matrix product
        keep = np.isfinite(radii) & (radii >= r_lo) & (radii <= r_hi)
        centres, radii = centres[keep], radii[keep]
        if len(radii) == 0:
            return empty
    fill = disc_fill(mask, centres, radii, ring_x, ring_y)
    keep = fill >= min_fill
    centres, radii, fill = centres[keep], radii[keep], fill[keep]
    if len(radii) == 0:
        return empty
    inl = inlier_matrix(x32, y32, usable, centres, radii, tol_min_px, tol_frac, 1.0)
    expected = 2 * np.pi * radii / spacing
    return centres, radii, fill, select_circles(inl, centres, radii, expected, min_coverage, max_fruits)


@_jit
def nearest_circle(x, y, centres, radii):
    """(N,) index of the circle each point (x, y) lies closest to, relative to its radius
    (|distance to the centre − r| / r; the first of equals)."""
    owner = np.zeros(len(x), np.int64)
    for i in range(len(x)):
        best = np.inf
        for j in range(len(radii)):
            rel = abs(np.hypot(x[i] - centres[j, 0], y[i] - centres[j, 1]) - radii[j]) / radii[j]
            if rel < best:
                best, owner[i] = rel, j
    return owner
