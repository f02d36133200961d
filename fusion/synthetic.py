"""Synthetic observations for developing and testing fusion without images.

Given true fruit centres, the true and the reported pose of a view and the rig, produce the
:class:`~pipeline.observation.Observation` objects perception would produce, with realistic
noise: stereo ``(u_left, u_right, v)`` in rectified pixels, bearing in ideal left pixels and a
perimeter-style range with a relative σ (fruit-size spread).
"""
from __future__ import annotations

import numpy as np

from pipeline.frames import invert_transform, look_at, transform_points
from pipeline.observation import Detection, Observation
from pipeline.rig import StereoRig, rectify
from pipeline.session import PoseSigma, View
from pipeline.sim.scenarios import perturb_pose  # noqa: F401  (how a robot reports a pose: the simulator's model)



def _numeric_jacobian(f, x: np.ndarray, h: float = 1e-4) -> np.ndarray:
    x = np.asarray(x, float)
    J = np.zeros((3, len(x)))
    for k in range(len(x)):
        d = np.zeros_like(x)
        d[k] = h
        J[:, k] = (f(x + d) - f(x - d)) / (2 * h)
    return J


def orbit_views(n: int, target: np.ndarray, distance: float, spread_rad: float, rng: np.random.Generator,
                sigma: PoseSigma | None, height_jitter: float = 0.05) -> list[tuple[View, np.ndarray]]:
    """``n`` views on an arc looking at ``target``; returns (View with reported pose, true pose)."""
    target = np.asarray(target, float)
    out = []
    for k, a in enumerate(np.linspace(-spread_rad / 2, spread_rad / 2, n)):
        eye = target + distance * np.array([np.sin(a), -np.cos(a), 0.0]) + [0, 0, rng.uniform(-height_jitter, height_jitter)]
        true = look_at(eye, target + rng.normal(0, 0.02, 3))
        reported = perturb_pose(true, sigma, rng) if sigma is not None else true.copy()
        out.append((View(f"v{k:03d}", left=None, right=None, world_T_left=reported, pose_sigma=sigma), true))
    return out


def synthetic_observations(view: View, true_world_T_left: np.ndarray, centers_world: np.ndarray, rig: StereoRig,
                           rng: np.random.Generator, method: str = "stereo", pixel_sigma: float = 0.3,
                           range_rel_sigma: float = 0.02, radius: float = 0.041, p_detect: float = 1.0,
                           outlier_rate: float = 0.0, min_depth: float = 0.2) -> tuple[list[Observation], list[int]]:
    """Observations of the fruits that the view sees, and the index of the true fruit of each.

    Parameters
    ----------
    view : the view (its ``world_T_left`` is the *reported* pose used for ``p_world``).
    true_world_T_left : (4, 4) true pose used to render the measurements.
    centers_world : (N, 3) true fruit centres, metres.
    method : 'stereo' (falls back to statistical for a monocular rig) or 'statistical'.
    pixel_sigma : 1-σ of centre pixels; range_rel_sigma : relative 1-σ of the range.
    outlier_rate : share of observations given an extra 6-pixel error (a bad fit).
    """
    centers_world = np.asarray(centers_world, float).reshape(-1, 3)
    K = rig.left.K
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    p_left_all = transform_points(invert_transform(true_world_T_left), centers_world)
    stereo = method == "stereo" and rig.right is not None
    if stereo:
        rect = rectify(rig)
        R1 = rect.R1
        sfx, sfy, scx, scy, b = rect.fx, rect.fy, rect.cx_left, rect.cy, rect.baseline
    obs, truth = [], []
    for n, p in enumerate(p_left_all):
        if p[2] < min_depth:
            continue
        u, v = fx * p[0] / p[2] + cx, fy * p[1] / p[2] + cy
        if not (0 <= u < rig.left.width and 0 <= v < rig.left.height) or rng.uniform() > p_detect:
            continue
        extra = rng.normal(0, 6.0, 2) if rng.uniform() < outlier_rate else np.zeros(2)
        if stereo:
            pr = R1 @ p
            meas_true = np.array([sfx * pr[0] / pr[2] + scx, sfx * (pr[0] - b) / pr[2] + scx, sfy * pr[1] / pr[2] + scy])
            if not (0 <= meas_true[1] < rig.left.width):
                continue
            sig = np.full(3, pixel_sigma)
            meas = meas_true + rng.normal(0, pixel_sigma, 3) + [extra[0], extra[0], extra[1]]

            def tri(m):
                z = sfx * b / (m[0] - m[1])
                return R1.T @ np.array([(m[0] - scx) * z / sfx, (m[2] - scy) * z / sfy, z])

            p_est = tri(meas)
            J = _numeric_jacobian(tri, meas)
            cov_left = J @ np.diag(sig ** 2) @ J.T
            bearing = np.array([fx * p_est[0] / p_est[2] + cx, fy * p_est[1] / p_est[2] + cy])
            rng_m = rng_s = None
            stereo_px, stereo_sig = meas, sig
        else:
            bearing = np.array([u, v]) + rng.normal(0, pixel_sigma, 2) + extra
            rng_m = float(np.linalg.norm(p) * (1 + rng.normal(0, range_rel_sigma)))
            rng_s = float(range_rel_sigma * rng_m)

            def back(m):
                ray = np.array([(m[0] - cx) / fx, (m[1] - cy) / fy, 1.0])
                return m[2] * ray / np.linalg.norm(ray)

            x = np.array([bearing[0], bearing[1], rng_m])
            p_est = back(x)
            J = _numeric_jacobian(back, x)
            cov_left = J @ np.diag([pixel_sigma ** 2, pixel_sigma ** 2, rng_s ** 2]) @ J.T
            stereo_px = stereo_sig = None
        R = view.world_T_left[:3, :3]
        a_px = fx * radius / p[2]
        det = Detection(centroid=bearing.copy(), semi_axes=np.array([a_px, a_px]), angle=0.0,
                        perimeter=2 * np.pi * a_px, area=np.pi * a_px ** 2, quality=1.0,
                        visible_fraction=1.0, fit_residual=0.2, raw_centroid=rig.left.project(p[None])[0])
        obs.append(Observation(view_id=view.id, det_id=len(obs), method="stereo" if stereo else "statistical",
                               left=det, p_left=p_est, cov_left=cov_left,
                               p_world=transform_points(view.world_T_left, p_est), cov_world=R @ cov_left @ R.T,
                               bearing_px=bearing, bearing_sigma_px=float(pixel_sigma), quality=1.0,
                               stereo_px=stereo_px, stereo_sigma_px=stereo_sig, range_m=rng_m, range_sigma_m=rng_s))
        truth.append(n)
    return obs, truth


def random_canopy(n: int, rng: np.random.Generator, center=(0.0, 0.0, 1.0), extent=(0.6, 0.3, 0.5),
                  min_separation: float = 0.085) -> np.ndarray:
    """(n, 3) fruit centres in a box, at least ``min_separation`` apart (touching allowed)."""
    center = np.asarray(center, float)
    pts = np.zeros((0, 3))
    while len(pts) < n:
        p = center + rng.uniform(-0.5, 0.5, 3) * extent
        if not len(pts) or np.min(np.linalg.norm(pts - p, axis=1)) >= min_separation:
            pts = np.vstack([pts, p])
    return pts


def synthetic_scenario(seed: int = 0, n_fruits: int = 30, n_views: int = 8, method: str = "stereo",
                       sigma: PoseSigma | None = PoseSigma(0.003, np.radians(0.1)), distance: float = 0.9,
                       spread_deg: float = 60.0, rig: StereoRig | None = None, **obs_kwargs):
    """A reproducible synthetic session: ``(rig, centres, [(view, true_pose, observations, truth)])``.

    Every view has its own random stream (seeded by ``seed`` and its index), so any subset of
    views can be regenerated identically, e.g. by a subprocess in a kill test.
    """
    from pipeline.rig import thesis_rig

    rig = rig or thesis_rig()
    rng = np.random.default_rng(seed)
    centres = random_canopy(n_fruits, rng, center=(0.0, 0.0, 1.0), extent=(0.5, 0.3, 0.4))
    views = orbit_views(n_views, np.array([0.0, 0.0, 1.0]), distance, np.radians(spread_deg), rng, sigma)
    out = []
    for k, (view, true) in enumerate(views):
        view_rng = np.random.default_rng([seed, k])
        obs, truth = synthetic_observations(view, true, centres, rig, view_rng, method=method, **obs_kwargs)
        out.append((view, true, obs, truth))
    return rig, centres, out


def score_map(fruits, centres: np.ndarray, max_dist: float = 0.04) -> dict:
    """Compare map fruits with true centres (one-to-one, Hungarian, within ``max_dist`` metres).

    Returns a dict: ``matched`` list of (fruit index, true index), ``errors`` (K,) metres,
    ``rms`` metres, ``recall`` (share of true fruits matched), ``precision`` (share of map
    fruits matched), ``within_3sigma`` (share of matched errors with Mahalanobis distance under
    the 3-σ χ²(3) bound, i.e. 3-σ in the covariance's own metric, χ² = 14.16 at 99.7 %).
    """
    from scipy.optimize import linear_sum_assignment
    from scipy.stats import chi2

    centres = np.asarray(centres, float).reshape(-1, 3)
    if not fruits or not len(centres):
        return {"matched": [], "errors": np.zeros(0), "rms": float("nan"), "recall": 0.0,
                "precision": 0.0 if fruits else float("nan"), "within_3sigma": float("nan")}
    P = np.array([f.position for f in fruits])
    d = np.linalg.norm(P[:, None] - centres[None], axis=2)
    rows, cols = linear_sum_assignment(np.where(d < max_dist, d, 1e6))
    pairs = [(int(r), int(c)) for r, c in zip(rows, cols) if d[r, c] < max_dist]
    err = np.array([d[r, c] for r, c in pairs])
    bound = chi2.ppf(chi2.cdf(9, 1), 3)  # 3-σ (99.73 %) region in 3-D
    inside = [float((P[r] - centres[c]) @ np.linalg.solve(fruits[r].covariance, P[r] - centres[c])) <= bound
              for r, c in pairs]
    return {"matched": pairs, "errors": err, "rms": float(np.sqrt(np.mean(err ** 2))) if len(err) else float("nan"),
            "recall": len(pairs) / len(centres), "precision": len(pairs) / len(fruits),
            "within_3sigma": float(np.mean(inside)) if inside else float("nan")}
