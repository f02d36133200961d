"""Plain data the map hands to its readers (planner, exporter, logger)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

STATUSES = ("tentative", "confirmed", "picked", "lost")

# 1-σ per axis of the part of a fruit's centre error that views do not average out: the same
# leaf hides the same side of a fruit from neighbouring viewpoints, so its per-view errors are
# correlated, which the factor graph (independent measurements) does not know.  Association adds
# it to the innovation covariance; the map adds it to the marginal it reports.  Measured on the
# simulated canopy: with it 0.96–0.99 of fused errors lie within 3σ, without it 0.84–0.86.
CENTRE_BIAS_SIGMA_M = 0.004


@dataclass
class MapFruit:
    """One fruit of the fused map, world frame.

    Attributes
    ----------
    id : stable id, e.g. 'F0007'.
    position : (3,) fused centre, metres.
    covariance : (3, 3) marginal covariance of ``position``, m².
    status : one of :data:`STATUSES`.
    n_views : number of views that observed it.
    first_seen, last_seen : view ids.
    seen_from : (K, 3) optical centres of the left camera in the views that observed it
        (world, metres): the lines of sight towards the fruit are free of foliage.
    radius : expected fruit radius, metres (from the size prior or the observations).
    """

    id: str
    position: np.ndarray
    covariance: np.ndarray
    status: str
    n_views: int
    first_seen: str
    last_seen: str
    seen_from: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    radius: float = 0.041

    @property
    def sigma(self) -> np.ndarray:
        """(3,) 1-σ per world axis, metres."""
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    @property
    def sigma_3d(self) -> float:
        """√trace of ``covariance``: the RMS 3-D position error the map reports, metres."""
        return sigma_3d(self.covariance)


def sigma_3d(covariance: np.ndarray) -> float:
    """√trace of a (3, 3) position covariance (m²): its RMS 3-D error, metres."""
    return float(np.sqrt(max(float(np.trace(covariance)), 0.0)))
