"""Picking order: exact DP vs brute force, fast-tsp open path, drop-off option."""
import numpy as np
import pytest

from planning.order import (brute_force, drop_order, fast_tsp_order, greedy_order, held_karp, path_cost,
                            solve_order)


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
