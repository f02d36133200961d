"""Picking order: open-path TSP from the robot's position over a path-cost matrix.

Node 0 of every cost matrix is the start; nodes 1..n are the fruit (their pre-grasp points).

* n ≤ ``EXACT_MAX`` (12): exact Held–Karp dynamic programming (numpy, O(2ⁿ n²)).
* larger n: fast-tsp (MIT; ``fast_tsp.find_tour``) — chosen by measurement (docs/planning.md).
  The open path uses a dummy node next to the start: d(dummy, start) = 0, d(dummy, j) = M with
  M > any edge, so every tour pays M exactly once and the optimum keeps dummy beside the start;
  cutting it out leaves a Hamiltonian path from the start with a free end.
* fast-tsp searches for a fixed wall-clock time, so on a loaded machine it can stop at another of
  several tours of the same cost (two fruit whose legs cost the same either way round), and a
  plan would not repeat.  Above fast-tsp's own exact range its tour is therefore settled by
  :func:`settle_tour`: a deterministic local search over integer micrometres that also takes
  equal-cost moves to a lexicographically smaller tour, so every tour of a tie reaches the same one.
* ``drop``: a drop-off after every fruit makes the cost start→f₁ + Σ(fᵢ→drop) + Σ_{i≥2}(drop→fᵢ),
  so only the first fruit matters; it is chosen exactly.
"""
from __future__ import annotations

import itertools

import numpy as np

EXACT_MAX = 12
#: fast-tsp solves problems of up to this many nodes exactly (its ``find_tour`` docs); above it,
#: its time-budgeted local search, whose tour :func:`settle_tour` settles
FAST_TSP_EXACT_NODES = 20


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
    sym = 0.5 * (c + c.T)
    scale = 60000.0 / max(c.max(), 1e-9)
    tour = fast_tsp.find_tour(_int_matrix(sym, scale).tolist(), float(time_budget), stop_when_converged=True)
    i0 = tour.index(0)
    tour = tour[i0:] + tour[:i0]
    if len(tour) > FAST_TSP_EXACT_NODES:
        tour = settle_tour(_int_matrix(sym, 1e6), tour)
    if not closed:
        dummy = len(c) - 1
        if tour[-1] != dummy:          # dummy sits right after 0: walk the tour the other way
            tour = [0] + tour[1:][::-1]
        tour = [t for t in tour if t != dummy]
    return [t for t in tour if t != 0]


def settle_tour(d: np.ndarray, tour: list[int], max_steps: int | None = None) -> list[int]:
    """A closed tour improved by 2-opt and by moving runs of 1–3 nodes, until no move helps.

    A move is taken when it lowers the tour's cost, or keeps it and makes the tour (node list from
    ``tour[0]``, which stays first) lexicographically smaller.  So the result depends only on
    ``d`` and on which tie the start belongs to: fast-tsp stopped by its clock at either of two
    equal-cost tours gives the same tour here (why: the module docstring).  Each step takes the
    move that lowers the cost most (the first in scan order among equals); only when none does, the
    equal-cost move whose tour differs first at the earliest place, with the smallest node there.

    Parameters
    ----------
    d : (m, m) int64 symmetric costs (integers, so that equal costs compare equal).
    tour : a permutation of 0..m-1.
    max_steps : at most this many moves (default 2 m): a bound for costs with many ties, where
        ordering the tied nodes could take many steps; still deterministic.

    Returns
    -------
    list[int] : the settled tour, starting with ``tour[0]``.
    """
    d = np.asarray(d, np.int64)
    t = np.array(tour, np.int64)
    m = len(t)
    if m < 4:
        return [int(x) for x in t]
    for _ in range(2 * m if max_steps is None else max_steps):
        nxt = np.roll(t, -1)
        edge = d[t, nxt]                      # edge[k]: cost of t[k] → t[k+1]
        best_delta, best_move = 0, None
        tie = None                            # ((place of the first change, node there), move)
        # 2-opt: reverse t[i..j] (1 ≤ i < j ≤ m-1); t[0] stays first; the tour changes first at i
        for i in range(1, m - 1):
            j = np.arange(i + 1, m)
            delta = d[t[i - 1], t[j]] + d[t[i], nxt[j]] - edge[i - 1] - edge[j]
            k = int(np.argmin(delta))
            if delta[k] < best_delta:
                best_delta, best_move = int(delta[k]), ("rev", i, int(j[k]))
            if best_move is None:
                z = j[(delta == 0) & (t[j] < t[i])]
                if len(z):
                    jj = int(z[np.argmin(t[z])])
                    tie = min(tie, ((i, int(t[jj])), ("rev", i, jj)), key=_tie_key)
        # move the run t[i..i+L-1] between t[k] and t[k+1], either way round
        for L in (1, 2, 3):
            for i in range(1, m - L + 1):
                s0, sL = t[i], t[i + L - 1]
                a, b = t[i - 1], t[(i + L) % m]
                gain = edge[i - 1] + edge[i + L - 1] - d[a, b]
                k = np.concatenate([np.arange(0, i - 1), np.arange(i + L, m)])
                if len(k) == 0:
                    continue
                p, q = t[k], nxt[k]
                for flip in (False, True):
                    first, last = (sL, s0) if flip else (s0, sL)
                    delta = d[p, first] + d[last, q] - d[p, q] - gain
                    kk = int(np.argmin(delta))
                    if delta[kk] < best_delta:
                        best_delta, best_move = int(delta[kk]), ("move", i, L, int(k[kk]), flip)
                    if best_move is None:
                        # forward (k ≥ i+L): the tour changes first at i, to t[i+L];
                        # backward (k < i-1): at k+1, to the run's first node
                        place = np.where(k > i, i, k + 1)
                        node = np.where(k > i, t[(i + L) % m], first)
                        ok = (delta == 0) & (node < t[place])
                        if ok.any():
                            c = np.flatnonzero(ok)
                            c = c[np.lexsort((node[c], place[c]))[0]]
                            tie = min(tie, ((int(place[c]), int(node[c])), ("move", i, L, int(k[c]), flip)),
                                      key=_tie_key)
        if best_move is not None:
            t = _apply_move(t, best_move)
        elif tie is not None:
            t = _apply_move(t, tie[1])
        else:
            break
    return [int(x) for x in t]


def _tie_key(entry):
    """Order of equal-cost candidates in :func:`settle_tour`; None (no candidate yet) last."""
    return (1, ()) if entry is None else (0, entry[0])


def _apply_move(t: np.ndarray, move) -> np.ndarray:
    """The tour after one :func:`settle_tour` move."""
    if move[0] == "rev":
        _, i, j = move
        return np.concatenate([t[:i], t[i:j + 1][::-1], t[j + 1:]])
    _, i, L, k, flip = move
    run = t[i:i + L][::-1] if flip else t[i:i + L]
    rest = np.concatenate([t[:i], t[i + L:]])
    at = k if k < i else k - L               # t[k]'s place once the run is out
    return np.concatenate([rest[:at + 1], run, rest[at + 1:]])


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
