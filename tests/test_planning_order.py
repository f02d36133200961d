"""Picking order: exact DP vs brute force, fast-tsp open path, drop-off option."""
import numpy as np
import pytest

from planning.order import (brute_force, drop_order, fast_tsp_order, greedy_order, held_karp, path_cost,
                            settle_tour, solve_order)


def _points_cost(n, seed):
    rng = np.random.default_rng(seed)
    p = rng.uniform(0, 1, (n + 1, 3))
    return np.linalg.norm(p[:, None] - p[None], axis=2)


@pytest.mark.parametrize("n,seed", [(1, 0), (2, 1), (5, 2), (7, 3), (8, 4)])
@pytest.mark.parametrize("closed", [False, True])
def test_held_karp_matches_brute_force(n, seed, closed):
    C = _points_cost(n, seed)
    hk, bf = held_karp(C, closed), brute_force(C, closed)
    assert sorted(hk) == list(range(1, n + 1))
    assert path_cost(C, hk, closed) == pytest.approx(path_cost(C, bf, closed), abs=1e-9)


def test_held_karp_asymmetric_matches_brute_force():
    rng = np.random.default_rng(7)
    C = rng.uniform(1, 10, (8, 8))
    np.fill_diagonal(C, 0)
    assert path_cost(C, held_karp(C)) == pytest.approx(path_cost(C, brute_force(C)))


def test_held_karp_n12_beats_greedy():
    C = _points_cost(12, 5)
    hk = held_karp(C)
    assert sorted(hk) == list(range(1, 13))
    assert path_cost(C, hk) <= path_cost(C, greedy_order(C)) + 1e-9


def test_fast_tsp_open_path_is_optimal_on_small_instance():
    # n = 10 through the dummy-node construction (fast-tsp is exact up to 20 nodes)
    C = _points_cost(10, 11)
    ft = fast_tsp_order(C, closed=False, time_budget=0.1)
    assert sorted(ft) == list(range(1, 11))
    assert path_cost(C, ft) == pytest.approx(path_cost(C, held_karp(C)), rel=1e-3)


def test_solve_order_large_n_is_permutation_and_good():
    C = _points_cost(40, 3)
    o = solve_order(C, time_budget=0.1)
    assert sorted(o) == list(range(1, 41))
    assert path_cost(C, o) < path_cost(C, greedy_order(C))


def test_drop_order_is_exact():
    C = _points_cost(6, 9)
    drop = 6
    fruits = [1, 2, 3, 4, 5]
    o = drop_order(C, drop, fruits)

    def cost(order):
        seq = [0]
        for f in order:
            seq += [f, drop]
        return sum(C[a, b] for a, b in zip(seq[:-1], seq[1:]))

    import itertools
    best = min(cost(p) for p in itertools.permutations(fruits))
    assert cost(o) == pytest.approx(best)


def _tour_cost(d, t):
    """Closed-tour cost of ``t`` (which starts at node 0, as settle_tour keeps it)."""
    assert t[0] == 0
    return path_cost(d, t[1:], closed=True)


def test_settle_tour_reaches_a_local_optimum_and_never_costs_more():
    rng = np.random.default_rng(4)
    p = rng.uniform(0, 1, (30, 3))
    d = np.rint(1e6 * np.linalg.norm(p[:, None] - p[None], axis=2)).astype(np.int64)
    start = [0, *rng.permutation(np.arange(1, 30)).tolist()]
    t = settle_tour(d, start)
    assert t[0] == 0 and sorted(t) == list(range(30))
    assert _tour_cost(d, t) < _tour_cost(d, start)
    for i in range(1, 29):  # no 2-opt move lowers it
        for j in range(i + 1, 30):
            assert _tour_cost(d, t[:i] + t[i:j + 1][::-1] + t[j + 1:]) >= _tour_cost(d, t)


def test_settle_tour_gives_one_tour_for_every_tour_of_a_tie():
    """Nodes 3 and 5 sit at one place: a tour and the same tour with them swapped cost the same,
    and fast-tsp, stopped by its clock, can return either.  Both settle to the same tour."""
    rng = np.random.default_rng(5)
    p = rng.uniform(0, 1, (24, 3))
    p[5] = p[3]
    d = np.rint(1e6 * np.linalg.norm(p[:, None] - p[None], axis=2)).astype(np.int64)
    a = settle_tour(d, list(range(24)))
    i, j = a.index(3), a.index(5)
    b = list(a)
    b[i], b[j] = 5, 3
    assert _tour_cost(d, a) == _tour_cost(d, b) and a != b
    assert settle_tour(d, b) == settle_tour(d, a) == min(a, b)


def test_fast_tsp_order_repeats_whatever_the_budget():
    """Above fast-tsp's exact range its search stops by the clock; the order must not depend on
    it (a plan, and so the demo, repeats).  Eight pairs of fruit share a place here."""
    rng = np.random.default_rng(6)
    p = rng.uniform(0, 1, (31, 3))
    p[16:24] = p[1:9]
    C = np.linalg.norm(p[:, None] - p[None], axis=2)
    orders = {tuple(fast_tsp_order(C, time_budget=b)) for b in (0.002, 0.01, 0.05, 0.2, 0.01)}
    assert len(orders) == 1
    assert sorted(next(iter(orders))) == list(range(1, 31))
