"""Data association of one view's observations with the map's fruits.

Stages, each a global assignment (``scipy.optimize.linear_sum_assignment``):

1. **match**: every active map fruit that is predicted in front of the camera and inside the
   image is compared with every observation by the Mahalanobis distance of the 3D innovation
   ``p_obs − p_map`` under ``Σ_map + Σ_obs + Σ_pose + σ_model² I`` (``Σ_pose`` propagates the
   view's pose σ to the point, ``σ_model`` covers unmodelled centre bias, e.g. from occlusion);
   pairs beyond the χ²(3) gate are not allowed.
2. **move**: observations still unmatched may match a visible, still unmatched fruit within
   ``move_radius_m`` (Euclidean) — a fruit whose branch sprang back.  The caller gives it a new
   landmark epoch instead of spawning a duplicate.  Fruit predicted just outside the image
   (``move_margin_share``) count too: a fruit by the border may have moved into view.
3. **absorb**: observations within ``absorb_radius_m`` of a picked fruit are dropped (the empty
   place where a fruit was picked must not spawn a new fruit).
4. everything else starts a new tentative fruit.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.stats import chi2

from pipeline.frames import invert_transform, transform_points

from .model import CENTRE_BIAS_SIGMA_M

_FORBIDDEN = 1e12


@dataclass
class AssociationConfig:
    """Gates and radii (metres)."""

    gate_probability: float = 0.99
    model_sigma_m: float = CENTRE_BIAS_SIGMA_M
    move_radius_m: float = 0.06
    absorb_radius_m: float = 0.04
    image_margin_px: float = 0.0
    move_margin_share: float = 0.15  # stage 2 also looks at fruit this share of the image outside it

    @property
    def gate_chi2(self) -> float:
        return float(chi2.ppf(self.gate_probability, 3))


@dataclass
class MapCandidate:
    """A map fruit as association sees it (world frame)."""

    fruit_id: str
    position: np.ndarray
    covariance: np.ndarray
    status: str


@dataclass
class Association:
    """Result: indices into the observation list and the candidate list."""

    matches: list[tuple[int, int]] = field(default_factory=list)
    moved: list[tuple[int, int]] = field(default_factory=list)
    absorbed: list[int] = field(default_factory=list)
    new: list[int] = field(default_factory=list)
    visible: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    mahalanobis2: dict[tuple[int, int], float] = field(default_factory=dict)


def predicted_visible(points_world: np.ndarray, world_T_left: np.ndarray, K: np.ndarray, width: int, height: int,
                      margin_px: float = 0.0, min_depth: float = 0.05) -> np.ndarray:
    """(M,) bool: the point projects in front of the left camera and inside the image (ideal pixels)."""
    p = transform_points(invert_transform(world_T_left), np.asarray(points_world, float).reshape(-1, 3))
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * p[:, 0] / z + K[0, 2]
        v = K[1, 1] * p[:, 1] / z + K[1, 2]
    return (z > min_depth) & (u >= -margin_px) & (u < width + margin_px) & (v >= -margin_px) & (v < height + margin_px)


def pose_point_covariance(points_world: np.ndarray, world_T_left: np.ndarray, sigma_t: float | None,
                          sigma_r: float | None) -> np.ndarray:
    """(M, 3, 3) world covariance of points seen from a pose with 1-σ ``sigma_t`` (m), ``sigma_r`` (rad).

    With a right perturbation ``world_T_left · Exp([ω, ν])``, a camera-frame point ``p_c`` moves by
    ``R (−[p_c]× ω + ν)`` in the world.
    """
    pts = np.asarray(points_world, float).reshape(-1, 3)
    if sigma_t is None or sigma_r is None:
        return np.zeros((len(pts), 3, 3))
    R = world_T_left[:3, :3]
    p_c = transform_points(invert_transform(world_T_left), pts)
    skew = np.zeros((len(pts), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -p_c[:, 2], p_c[:, 1], -p_c[:, 0]
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = p_c[:, 2], -p_c[:, 1], p_c[:, 0]
    cam_cov = sigma_r ** 2 * skew @ skew.transpose(0, 2, 1) + sigma_t ** 2 * np.eye(3)
    return R @ cam_cov @ R.T


def associate(obs_world: np.ndarray, obs_cov: np.ndarray, candidates: list[MapCandidate], world_T_left: np.ndarray,
              sigma_t: float | None, sigma_r: float | None, K: np.ndarray, width: int, height: int,
              config: AssociationConfig | None = None) -> Association:
    """Associate ``K`` observations (world positions (K,3), covariances (K,3,3)) with map candidates."""
    cfg = config or AssociationConfig()
    obs_world = np.asarray(obs_world, float).reshape(-1, 3)
    n_obs, n_cand = len(obs_world), len(candidates)
    result = Association(visible=np.zeros(n_cand, bool))
    if n_obs == 0:
        return result
    if n_cand == 0:
        result.new = list(range(n_obs))
        return result
    pos = np.array([c.position for c in candidates])
    cov = np.array([c.covariance for c in candidates])
    status = np.array([c.status for c in candidates])
    visible = predicted_visible(pos, world_T_left, K, width, height, cfg.image_margin_px)
    result.visible = visible
    active = visible & np.isin(status, ("tentative", "confirmed"))
    idx_active = np.flatnonzero(active)
    taken_obs: set[int] = set()
    taken_cand: set[int] = set()

    if len(idx_active):
        pose_cov = pose_point_covariance(pos[idx_active], world_T_left, sigma_t, sigma_r)
        S = (cov[idx_active][None] + pose_cov[None] + np.asarray(obs_cov, float)[:, None]
             + cfg.model_sigma_m ** 2 * np.eye(3))                       # (K, A, 3, 3)
        d = obs_world[:, None, :] - pos[idx_active][None]                  # (K, A, 3)
        d2 = np.einsum("kai,kai->ka", d, np.linalg.solve(S, d[..., None])[..., 0])
        gate = cfg.gate_chi2
        cost = np.where(d2 <= gate, d2, _FORBIDDEN)
        rows, cols = linear_sum_assignment(cost)
        for r, c in zip(rows, cols):
            if cost[r, c] < _FORBIDDEN:
                m = int(idx_active[c])
                result.matches.append((int(r), m))
                result.mahalanobis2[(int(r), m)] = float(d2[r, c])
                taken_obs.add(int(r))
                taken_cand.add(m)

        # Stage 2: large innovation on an otherwise free fruit → the fruit moved.
        free_obs = [k for k in range(n_obs) if k not in taken_obs]
        margin = cfg.move_margin_share * max(width, height)
        near_view = predicted_visible(pos, world_T_left, K, width, height, margin) & np.isin(
            status, ("tentative", "confirmed"))
        free_cand = [int(m) for m in np.flatnonzero(near_view) if int(m) not in taken_cand]
        if free_obs and free_cand:
            dist = np.linalg.norm(obs_world[free_obs][:, None] - pos[free_cand][None], axis=2)
            cost = np.where(dist <= cfg.move_radius_m, dist, _FORBIDDEN)
            rows, cols = linear_sum_assignment(cost)
            for r, c in zip(rows, cols):
                if cost[r, c] < _FORBIDDEN:
                    result.moved.append((free_obs[r], free_cand[c]))
                    taken_obs.add(free_obs[r])
                    taken_cand.add(free_cand[c])

    picked = np.flatnonzero(status == "picked")
    for k in range(n_obs):
        if k in taken_obs:
            continue
        if len(picked) and np.min(np.linalg.norm(pos[picked] - obs_world[k], axis=1)) <= cfg.absorb_radius_m:
            result.absorbed.append(k)
        else:
            result.new.append(k)
    return result
