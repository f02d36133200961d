"""Approach poses: a pre-grasp point per fruit and the final short straight approach.

MAGALI/CITRUS principle: a fruit the rig saw has a free line of sight from the observing
camera centre, so the pre-grasp point is placed on that side — on the mean viewing direction
at ``fruit.radius + approach_distance`` from the centre — and the end-effector moves straight
in to the fruit centre from there.  If that point or segment collides, the individual viewing
directions are tried, then directions in growing cones around them, then longer stand-offs.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .obstacles import Exclusion, Workspace


@dataclass
class Approach:
    """How to reach one fruit.

    Attributes
    ----------
    fruit_id : fruit id.
    pregrasp : (3,) collision-free end-effector position outside the foliage, metres.
    grasp : (3,) fruit centre (end of the final approach), metres.
    direction : (3,) unit vector from the fruit towards the pre-grasp point.
    """

    fruit_id: str
    pregrasp: np.ndarray
    grasp: np.ndarray
    direction: np.ndarray

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.pregrasp - self.grasp))


def target_exclusion(fruit, approach_distance: float, workspace: Workspace | None = None) -> Exclusion:
    """What a fruit's own approach may ignore: its body and the foliage within the approach distance.

    With ``workspace``, also the bodies of map fruit that overlap the target's (centres closer
    than the sum of the radii): real fruit cannot overlap, so such a pair is one fruit mapped
    twice or two touching fruit whose estimates ran into each other — the gripper reaching the
    one reaches the other, and neither should block the other's approach.
    """
    c = np.asarray(fruit.position, float)
    also = ()
    if workspace is not None and len(workspace.fruit_centres):
        d = np.linalg.norm(workspace.fruit_centres - c, axis=1)
        overlap = d < workspace.fruit_radii + float(fruit.radius)
        also = tuple(fid for fid, o in zip(workspace.fruit_ids, overlap) if o and fid != fruit.id)
    return Exclusion(fruit.id, c, float(fruit.radius) + approach_distance, also)


def _unit(v):
    n = np.linalg.norm(v)
    return v / n if n > 1e-12 else None


def candidate_directions(fruit, fallback_towards=None, rng=None, n_cone: int = 24) -> list[np.ndarray]:
    """Unit directions to try, best first: mean line of sight, each line of sight, cones around them.

    Without recorded sightings the direction towards ``fallback_towards`` (e.g. the robot) is used.
    """
    p = np.asarray(fruit.position, float)
    seen = np.asarray(getattr(fruit, "seen_from", np.zeros((0, 3))), float).reshape(-1, 3)
    rays = [u for u in (_unit(s - p) for s in seen) if u is not None]
    base = []
    if rays:
        mean = _unit(np.mean(rays, axis=0))
        if mean is not None:
            base.append(mean)
        base.extend(rays[: 8])
    elif fallback_towards is not None:
        u = _unit(np.asarray(fallback_towards, float) - p)
        if u is not None:
            base.append(u)
    if not base:
        base.append(np.array([1.0, 0.0, 0.0]))
    rng = np.random.default_rng(0) if rng is None else rng
    out = list(base)
    for half_angle in (np.radians(20), np.radians(40)):
        for b in base[:1] + base[1:3]:
            for _ in range(n_cone // 3):
                w = rng.normal(size=3)
                w -= (w @ b) * b
                w = _unit(w)
                if w is None:
                    continue
                a = rng.uniform(0.3, 1.0) * half_angle
                out.append(np.cos(a) * b + np.sin(a) * w)
    return out


def find_approach(fruit, workspace: Workspace, approach_distance: float = 0.08, step: float = 0.005,
                  standoff_factors=(1.0, 1.5, 2.0, 3.0), fallback_towards=None,
                  retreat: float = 0.25, clearance: float = 0.03,
                  reach_box=None) -> tuple[Approach | None, str]:
    """Pre-grasp point and final approach for ``fruit``, or (None, reason).

    The pre-grasp point must be free with every obstacle (the legs between fruits end there);
    the straight final approach pre-grasp → centre is checked densely (≤ ``step`` m) ignoring
    the target's body and the foliage within ``radius + approach_distance`` of its centre.
    Candidates are preferred whose straight ``retreat`` (m) further out along the same direction
    is free and whose pre-grasp point has ``clearance`` (m) beyond the end-effector radius: a
    pre-grasp point in a pocket of leaves may be free yet unreachable from outside (and too
    tight for the path planner's inflated obstacles), while one on a free line of sight with
    some room around it leads out of the canopy.  With ``reach_box`` ((3,) low and high corners,
    world metres) a pre-grasp point must also lie in that box, the arm's workspace; the final
    approach then does too, as the box is convex and holds the fruit's centre.
    """
    p = np.asarray(fruit.position, float)
    r = float(fruit.radius)
    excl = target_exclusion(fruit, approach_distance, workspace)
    dirs = np.array(candidate_directions(fruit, fallback_towards=fallback_towards))
    # Candidates in order: stand-off factor major, direction order within.  The first candidate
    # of the best score wins, so a factor holding a candidate of the top score (a free retreat
    # and room) ends the search: the factors after it cannot hold an earlier one.
    blocked = {"pregrasp": 0, "approach": 0, "outside": 0}
    found, found_score = None, -1
    for factor in standoff_factors:
        pre = p + dirs * (r + approach_distance * factor)
        free = ~workspace.in_collision(pre)
        inside = in_box(pre, reach_box) if reach_box is not None else np.ones(len(pre), bool)
        ok = np.flatnonzero(free & inside)
        final_ok = workspace.segments_free(pre[ok], np.broadcast_to(p, (len(ok), 3)), step, excl)
        usable = ok[final_ok]
        blocked["pregrasp"] += int((~free).sum())
        blocked["outside"] += int((free & ~inside).sum())
        blocked["approach"] += int((~final_ok).sum())
        if not len(usable):
            continue
        out = (workspace.segments_free(pre[usable], pre[usable] + dirs[usable] * retreat, step)
               if retreat > 0 else np.ones(len(usable), bool))
        roomy = (workspace.has_clearance(pre[usable], clearance) if clearance > 0
                 else np.ones(len(usable), bool))
        score = out.astype(int) + roomy.astype(int)
        best = int(np.argmax(score))          # first candidate with the best score
        if score[best] > found_score:
            k = usable[best]
            found, found_score = Approach(fruit.id, pre[k], p.copy(), dirs[k]), int(score[best])
        if found_score == 2:
            break
    if found is not None:
        reason = "ok" if found_score == 2 else "ok (tight: no free retreat or little room)"
        return found, reason
    outside = f", {blocked['outside']} outside the reach box" if reach_box is not None else ""
    return None, (f"no collision-free approach: {len(dirs) * len(standoff_factors)} candidate "
                  f"pre-grasp points tried, {blocked['pregrasp']} inside obstacles{outside}, "
                  f"{blocked['approach']} with a blocked final approach")


def in_box(points, box) -> np.ndarray:
    """(N,) bool: which of ``points`` (N, 3) lie in ``box`` = (low (3,), high (3,)), edges included."""
    pts = np.asarray(points, float).reshape(-1, 3)
    lo, hi = (np.asarray(c, float) for c in box)
    return np.all((pts >= lo) & (pts <= hi), axis=1)
