"""The compiled loops of pipeline.kernels against the NumPy array code they replaced.

They promise the same IEEE operations in the same order, so the results are compared for
equality, not within a tolerance: a change that reorders the arithmetic shows here before it
moves a detection."""
import numpy as np
import pytest

from pipeline import kernels
from pipeline.arcs import _RING_X, _RING_Y, circle_features
from pipeline.ellipse import ANGLE_BINS, frame_coverage, frame_distance, frame_of_columns


@pytest.fixture
def outline():
    """A noisy circle's outline (200 points), a few hypotheses around it, some points unusable."""
    rng = np.random.default_rng(7)
    t = np.sort(rng.uniform(0, 2 * np.pi, 200))
    pts = np.round(np.column_stack([120 + 30 * np.cos(t), 90 + 26 * np.sin(t)]) + rng.normal(0, 0.6, (200, 2)))
    usable = rng.random(200) > 0.1
    centres = np.array([120.0, 90.0]) + rng.normal(0, 3, (40, 2))
    radii = 28 + rng.normal(0, 2, 40)
    return pts, usable, centres, radii


def test_circles_through_equals_the_array_formula():
    rng = np.random.default_rng(1)
    p1, p2, p3 = (rng.uniform(0, 640, (50, 2)) for _ in range(3))
    p3[0] = p1[0] + 2 * (p2[0] - p1[0])  # collinear: NaN
    ax, ay = p1.T
    bx, by = p2.T
    cx, cy = p3.T
    d = 2.0 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
    a2, b2, c2 = ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy
    with np.errstate(divide="ignore", invalid="ignore"):
        ux = (a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / d
        uy = (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / d
    radii = np.hypot(ax - ux, ay - uy)
    radii[np.abs(d) < 1e-9] = np.nan
    got_c, got_r = kernels.circles_through(ax.copy(), ay.copy(), bx.copy(), by.copy(), cx.copy(), cy.copy())
    assert np.isnan(got_r[0]) and np.isnan(got_c[0]).all()
    np.testing.assert_array_equal(got_r, radii)
    np.testing.assert_array_equal(got_c[1:], np.column_stack([ux, uy])[1:])


@pytest.mark.parametrize("loose", [1.0, 2.0])
def test_inlier_matrix_equals_the_float32_array_code(outline, loose):
    pts, usable, centres, radii = outline
    x32, y32 = pts[:, 0].astype(np.float32), pts[:, 1].astype(np.float32)
    c32 = centres.astype(np.float32)
    d2 = (x32[None] - c32[:, :1]) ** 2 + (y32[None] - c32[:, 1:]) ** 2
    tol = np.maximum(1.2, 0.05 * radii) * loose
    lo = (np.maximum(radii - tol, 0.0) ** 2).astype(np.float32)
    hi = ((radii + tol) ** 2).astype(np.float32)
    want = (d2 >= lo[:, None]) & (d2 <= hi[:, None]) & usable[None]
    got = kernels.inlier_matrix(x32, y32, usable, centres, radii, 1.2, 0.05, loose)
    assert want.any() and not want.all()
    np.testing.assert_array_equal(got, want)


def test_solve_circles_equals_the_cofactor_solve(outline):
    pts, usable, centres, radii = outline
    mean, feats = circle_features(pts)
    w = kernels.inlier_matrix(pts[:, 0].astype(np.float32), pts[:, 1].astype(np.float32), usable, centres, radii,
                              1.2, 0.05, 2.0).astype(float)
    w[0] = 0.0  # no points: NaN
    s = w @ feats
    a, b, c, d, e, n = s[:, 0], s[:, 1], s[:, 2], s[:, 3], s[:, 4], s[:, 5]
    r0, r1, r2 = -s[:, 6], -s[:, 7], -s[:, 8]
    c00, c01, c02 = d * n - e * e, c * e - b * n, b * e - c * d
    c11, c12, c22 = a * n - c * c, b * c - a * e, a * d - b * b
    det = a * c00 + b * c01 + c * c02
    ok = (n >= 3) & (np.abs(det) > 1e-9)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), np.nan)
        cx = -((c00 * r0 + c01 * r1 + c02 * r2) * inv) / 2
        cy = -((c01 * r0 + c11 * r1 + c12 * r2) * inv) / 2
        radii_want = np.sqrt(cx ** 2 + cy ** 2 - (c02 * r0 + c12 * r1 + c22 * r2) * inv)
    got_c, got_r = kernels.solve_circles(s, float(mean[0]), float(mean[1]))
    assert np.isnan(got_r[0]) and np.isfinite(got_r[1:]).all()
    np.testing.assert_array_equal(got_r, radii_want)
    np.testing.assert_array_equal(got_c, np.column_stack([cx + mean[0], cy + mean[1]]))
    assert np.all(np.abs(got_r[1:] - 28) < 4)  # the circles of the outline, about


def test_disc_fill_equals_the_sampled_share():
    mask = np.zeros((100, 120), np.uint8)
    mask[20:70, 30:90] = 255
    centres = np.array([[60.0, 45.0], [30.0, 20.0], [5.0, 5.0], [119.0, 50.0]])
    radii = np.array([20.0, 15.0, 10.0, 30.0])
    px = centres[:, :1] + radii[:, None] * _RING_X
    py = centres[:, 1:] + radii[:, None] * _RING_Y
    xi = np.clip(np.rint(px).astype(int), 0, 119)
    yi = np.clip(np.rint(py).astype(int), 0, 99)
    inside = (px >= 0) & (px <= 119) & (py >= 0) & (py <= 99)
    want = ((mask[yi, xi] > 0) & inside).sum(1) / np.maximum(inside.sum(1), 1)
    got = kernels.disc_fill(mask, centres, radii, _RING_X, _RING_Y)
    np.testing.assert_array_equal(got, want)
    assert got[0] == 1.0 and 0 < got[1] < 1


def test_select_circles_equals_the_sequential_selection(outline):
    pts, usable, centres, radii = outline
    # two fruit side by side: the second outline shifted by 55 px, its hypotheses too
    pts2 = np.vstack([pts, pts + [55, 0]])
    use2 = np.concatenate([usable, usable])
    c2, r2 = np.vstack([centres, centres + [55, 0]]), np.concatenate([radii, radii * 0.97])
    inl = kernels.inlier_matrix(pts2[:, 0].astype(np.float32), pts2[:, 1].astype(np.float32), use2, c2, r2,
                                1.2, 0.05, 1.0)
    expected = 2 * np.pi * r2 / 1.12
    explained, alive, want = np.zeros(len(pts2), bool), np.ones(len(r2), bool), []
    while alive.any() and len(want) < 12:
        score = np.where(alive, np.count_nonzero(inl & ~explained, axis=1) / expected, -1.0)
        best = int(np.argmax(score))
        if score[best] < 0.3:
            break
        want.append(best)
        explained |= inl[best]
        dist = np.hypot(*(c2 - c2[best]).T)
        alive &= ~((dist < 0.6 * np.maximum(r2, r2[best])) | ((dist < 0.9 * r2[best]) & (r2 < r2[best])))
        alive[best] = False
    got = kernels.select_circles(inl, c2, r2, expected, 0.3, 12).tolist()
    assert got == want and len(got) == 2  # one circle per fruit
    assert kernels.select_circles(inl, c2, r2, expected, 0.3, 1).tolist() == want[:1]


def test_near_ellipse_equals_the_frame_functions():
    rng = np.random.default_rng(3)
    t = rng.uniform(0, 2 * np.pi, 300)
    x = 200 + 40 * np.cos(t) * np.cos(0.4) - 30 * np.sin(t) * np.sin(0.4) + rng.normal(0, 2, 300)
    y = 150 + 40 * np.cos(t) * np.sin(0.4) + 30 * np.sin(t) * np.cos(0.4) + rng.normal(0, 2, 300)
    x[:40], y[:40] = 200 + rng.normal(0, 5, 40), 150 + rng.normal(0, 5, 40)  # interior points
    centre, axes, angle = np.array([200.5, 149.0]), np.array([40.0, 30.0]), 0.4
    u, v = frame_of_columns(x, y, centre, angle)
    d = frame_distance(u, v, axes)
    want = np.abs(d) <= 2.5
    sel, n, cov, dist = kernels.near_ellipse(x, y, centre[0], centre[1], np.cos(angle), np.sin(angle), axes[0],
                                             axes[1], 2.5, ANGLE_BINS, axes[0], axes[1])
    np.testing.assert_array_equal(sel, want)
    np.testing.assert_array_equal(dist, d[want])
    assert n == np.count_nonzero(want) and 0 < n < 300
    assert cov == frame_coverage(u[want], v[want], axes)
    # the coverage on other semi-axes (the detection's outline moved out by the boundary offset)
    _, _, cov_out, _ = kernels.near_ellipse(x, y, centre[0], centre[1], np.cos(angle), np.sin(angle), axes[0],
                                            axes[1], 2.5, ANGLE_BINS, axes[0] + 0.5, axes[1] + 0.5)
    assert cov_out == frame_coverage(u[want], v[want], axes + 0.5)


def test_kasa_circle_equals_refine_circles(outline):
    from pipeline.arcs import refine_circles

    pts = outline[0]
    c, r = kernels.kasa_circle(pts)
    want_c, want_r = refine_circles(pts, np.ones((1, len(pts))))
    assert r == want_r[0] and np.array_equal(c, want_c[0])
    assert abs(r - 28) < 3


def test_circle_features_equal_the_array_code(outline):
    pts = outline[0]
    mx, my, feats = kernels.circle_features(pts[:, 0].copy(), pts[:, 1].copy())
    mean, want = circle_features(pts)
    assert (mx, my) == (mean[0], mean[1])
    np.testing.assert_array_equal(feats, want)
