"""scripts/diagnose_map.py: each missed fruit and each phantom gets the cause the map's record shows."""
from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))

from diagnose_map import diagnose  # noqa: E402
from fusion.mapper import Mapper  # noqa: E402
from fusion.store import MapStore  # noqa: E402
from fusion.synthetic import synthetic_observations, synthetic_scenario  # noqa: E402


def test_causes_of_misses_and_phantoms(tmp_path):
    rig, centres, views = synthetic_scenario(seed=5, n_fruits=8, n_views=4, spread_deg=30.0)
    ids = [f"f{k}" for k in range(len(centres))]
    unseen, poor = 0, 1  # never observed; seen only by poor single-camera fits
    with MapStore(tmp_path / "m.sqlite") as store:
        mapper = Mapper(store, rig)
        for n, (view, true, obs, truth) in enumerate(views):
            keep = [o for o, k in zip(obs, truth) if k not in (unseen, poor)]
            stat, stat_truth = synthetic_observations(view, true, centres[[poor]], rig, np.random.default_rng(n),
                                                      method="statistical")
            keep += [replace(o, det_id=100, quality=0.3) for o in stat]   # below new_statistical_min_quality
            if n == len(views) - 1:  # a stereo estimate where no fruit is, in the last view
                ghost_point = true[:3, 3] + 1.0 * true[:3, 2] + 0.05 * true[:3, 1]
                assert np.min(np.linalg.norm(centres - ghost_point, axis=1)) > 0.09
                ghost, _ = synthetic_observations(view, true, ghost_point[None], rig, np.random.default_rng(99))
                keep += [replace(o, det_id=200, quality=0.5) for o in ghost]  # too poor to confirm alone
            mapper.ingest(view, keep)
        d = diagnose(store, centres, ids, set(ids))
    assert d["missed"] == {"f0": "no observation within 5 cm", "f1": "observations left out: single_low_quality"}
    # f0 was never observed; f1's poor single-camera fits, all left out, lie on its rays in every view
    assert d["ray_views"] == {"f0": (0, False), "f1": (len(views), True)}
    assert d["recall"] == 6 / 8
    assert list(d["phantoms"].values()) == ["nothing within 9 cm, no fruit on its rays (stereo, tentative)"]
    assert d["precision"] == 6 / 7
