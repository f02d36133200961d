"""Plain data the map hands to its readers (planner, exporter, logger)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

STATUSES = ("tentative", "confirmed", "picked", "lost")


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
