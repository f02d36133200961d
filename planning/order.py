"""Picking order: open-path TSP from the robot's position over a path-cost matrix.

Node 0 of every cost matrix is the start; nodes 1..n are the fruit (their pre-grasp points).

* n ≤ ``EXACT_MAX`` (12): exact Held–Karp dynamic programming (numpy, O(2ⁿ n²)).
* larger n: fast-tsp (MIT; ``fast_tsp.find_tour``) — chosen by measurement (docs/planning.md).
  The open path uses a dummy node next to the start: d(dummy, start) = 0, d(dummy, j) = M with
  M > any edge, so every tour pays M exactly once and the optimum keeps dummy beside the start;
  cutting it out leaves a Hamiltonian path from the start with a free end.
* ``drop``: a drop-off after every fruit makes the cost start→f₁ + Σ(fᵢ→drop) + Σ_{i≥2}(drop→fᵢ),
  so only the first fruit matters; it is chosen exactly.
"""
from __future__ import annotations

import itertools

import numpy as np

EXACT_MAX = 12


def path_cost(cost: np.ndarray, order, closed: bool = False) -> float:
    """Cost of visiting ``order`` (fruit node indices ≥ 1) starting at node 0."""
    seq = [0, *order] + ([0] if closed else [])
    return float(sum(cost[a, b] for a, b in zip(seq[:-1], seq[1:])))


def held_karp(cost: np.ndarray, closed: bool = False) -> list[int]:
    """Exact order of nodes 1..n from node 0 (open path, or closed tour back to 0)."""
    cost = np.asarray(cost, float)
    n = len(cost) - 1
    if n <= 0:
        return []
    if n == 1:
        return [1]
    full = 1 << n
    # dp[mask, j]: cheapest path from 0 through the set ``mask`` ending at node j+1
    dp = np.full((full, n), np.inf)
    parent = np.full((full, n), -1, dtype=np.int64)
    for j in range(n):
        dp[1 << j, j] = cost[0, j + 1]
    c = cost[1:, 1:]
    for mask in range(1, full):
        row = dp[mask]
        if not np.isfinite(row).any():
            continue
        # extend to every node k outside mask: best over j in mask of row[j] + c[j, k]
        total = row[:, None] + c                     # (j, k)
        best_j = np.argmin(total, axis=0)
        best = total[best_j, np.arange(n)]
        for k in range(n):
            bit = 1 << k
            if mask & bit or not np.isfinite(best[k]):
                continue
            m2 = mask | bit
            if best[k] < dp[m2, k]:
                dp[m2, k] = best[k]
                parent[m2, k] = best_j[k]
    last = dp[full - 1] + (cost[1:, 0] if closed else 0.0)
    j = int(np.argmin(last))
    mask, order = full - 1, []
    while j >= 0:
        order.append(j + 1)
        pj = int(parent[mask, j])
        mask ^= 1 << j
        j = pj
    return order[::-1]


def brute_force(cost: np.ndarray, closed: bool = False) -> list[int]:
    """Exact order by enumeration (tests only; n ≤ 9)."""
    n = len(cost) - 1
    best, best_c = [], np.inf
    for perm in itertools.permutations(range(1, n + 1)):
        cst = path_cost(cost, perm, closed)
        if cst < best_c - 1e-12:
            best, best_c = list(perm), cst
    return best


def _int_matrix(cost: np.ndarray, scale: float) -> np.ndarray:
    return np.rint(np.asarray(cost, float) * scale).astype(np.int64)


def fast_tsp_order(cost: np.ndarray, closed: bool = False, time_budget: float = 0.2) -> list[int]:
    """Near-optimal order with fast-tsp (symmetric costs; integer micrometres)."""
    import fast_tsp

    cost = np.asarray(cost, float)
    n = len(cost) - 1
    if n <= 0:
        return []
    finite = cost[np.isfinite(cost)]
    big = 10.0 * (finite.max() if len(finite) else 1.0) + 1.0
    c = np.where(np.isfinite(cost), cost, big)
    if not closed:
        m = len(c)
        M = c.max() + 1.0
        aug = np.zeros((m + 1, m + 1))
        aug[:m, :m] = c
        aug[m, 1:m] = aug[1:m, m] = M
        c = aug
    # fast-tsp wants integers below 2¹⁶ per edge: scale so the largest edge fits
    scale = 60000.0 / max(c.max(), 1e-9)
    d = _int_matrix(0.5 * (c + c.T), scale)
    tour = fast_tsp.find_tour(d.tolist(), float(time_budget), stop_when_converged=True)
    i0 = tour.index(0)
    tour = tour[i0:] + tour[:i0]
    if not closed:
        dummy = len(c) - 1
        if tour[-1] != dummy:          # dummy sits right after 0: walk the tour the other way
            tour = [0] + tour[1:][::-1]
        tour = [t for t in tour if t != dummy]
    return [t for t in tour if t != 0]


def solve_order(cost: np.ndarray, closed: bool = False, time_budget: float = 0.2) -> list[int]:
    """Best order of nodes 1..n from node 0: exact for n ≤ 12, fast-tsp beyond."""
    n = len(cost) - 1
    if n <= EXACT_MAX:
        return held_karp(cost, closed)
    return fast_tsp_order(cost, closed, time_budget)


def drop_order(cost: np.ndarray, drop: int, fruit_nodes, closed: bool = False, tie_order=None) -> list[int]:
    """Exact order with a drop-off (node ``drop``) after every fruit.

    Only the first fruit changes the total (start→f₁ instead of drop→f₁); the rest follow
    ``tie_order`` (default: nearest to the drop-off first, so a cut-short run picks the
    cheap fruit).
    """
    fruit_nodes = list(fruit_nodes)
    if not fruit_nodes:
        return []
    gain = [cost[0, f] - cost[drop, f] for f in fruit_nodes]
    first = fruit_nodes[int(np.argmin(gain))]
    rest = [f for f in fruit_nodes if f != first]
    if tie_order is None:
        rest.sort(key=lambda f: cost[drop, f])
    else:
        rank = {f: i for i, f in enumerate(tie_order)}
        rest.sort(key=lambda f: rank.get(f, len(rank)))
    return [first, *rest]


def greedy_order(cost: np.ndarray) -> list[int]:
    """Nearest-neighbour order from node 0 (a baseline for comparison)."""
    n = len(cost) - 1
    left, cur, out = set(range(1, n + 1)), 0, []
    while left:
        nxt = min(left, key=lambda j: (cost[cur, j], j))
        out.append(nxt)
        left.remove(nxt)
        cur = nxt
    return out
