"""Fusion's distances follow the session's fruit size (fusion.mapper.for_fruit_size): scaled by
the fruit's mean semi-axis over the thesis fruit's, and unchanged for the thesis's fruit."""
from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest

from fusion.mapper import (FRUIT_SIZED_ASSOCIATION_FIELDS, FRUIT_SIZED_FIELDS, THESIS_MEAN_SEMI_AXIS_M, Mapper,
                           MapperConfig, for_fruit_size)
from fusion.store import MapStore
from fusion.synthetic import orbit_views, synthetic_observations
from pipeline.rig import thesis_rig
from pipeline.session import FruitPrior, PoseSigma

SMALL = FruitPrior((0.030, 0.030, 0.027), 0.0015)  # `citrusmap simulate --fruit-size 0.030,0.027`


def test_the_thesis_fruit_keeps_every_distance():
    from pipeline.estimate import DEFAULT_FRUIT

    assert THESIS_MEAN_SEMI_AXIS_M == pytest.approx(np.mean(DEFAULT_FRUIT.semi_axes))
    config = MapperConfig()
    assert for_fruit_size(config, None) is config
    assert for_fruit_size(config, float(np.mean(DEFAULT_FRUIT.semi_axes))) == MapperConfig()
    with pytest.raises(ValueError):
        for_fruit_size(config, 0.0)


def test_small_fruit_scale_the_distances_and_nothing_else():
    base = MapperConfig(merge_distance_m=0.03)  # a caller's own value is scaled too
    scale = SMALL.mean_semi_axis_m / THESIS_MEAN_SEMI_AXIS_M
    assert scale == pytest.approx(0.029 / 0.0421667, rel=1e-4)
    small = for_fruit_size(base, SMALL.mean_semi_axis_m)
    assert small.merge_distance_m == pytest.approx(0.03 * scale)
    for name in FRUIT_SIZED_FIELDS:
        assert getattr(small, name) == pytest.approx(scale * getattr(base, name))
    for name in FRUIT_SIZED_ASSOCIATION_FIELDS:
        assert getattr(small.association, name) == pytest.approx(scale * getattr(base.association, name))
    assert small.association.move_radius_m == pytest.approx(0.0413, abs=1e-4)
    # everything else, σ's included, as it was
    assert dataclasses.replace(small, association=base.association,
                               **{n: getattr(base, n) for n in FRUIT_SIZED_FIELDS}) == base
    assert dataclasses.replace(small.association, **{n: getattr(base.association, n)
                                                     for n in FRUIT_SIZED_ASSOCIATION_FIELDS}) == base.association


def test_a_small_fruits_unmapped_neighbour_is_a_new_fruit_not_a_move(tmp_path):
    """Two 30 mm fruit 5.5 cm apart (about touching). Three views see only the first; a fourth
    sees only the second (the first hidden). Before any pick, the thesis fruit's 6 cm move radius
    takes it for the first fruit moved and ignores it; the radius scaled to these fruit (4.1 cm)
    maps it as the fruit it is."""
    rig = thesis_rig()
    rng = np.random.default_rng(4)
    sigma = PoseSigma(0.002, np.radians(0.1))
    centres = np.array([[0.0, 0.0, 1.0], [0.055, 0.0, 1.0]])
    views = orbit_views(4, np.array([0.03, 0.0, 1.0]), 0.8, np.radians(30), rng, sigma)

    def run(config, name):
        with MapStore(tmp_path / f"{name}.sqlite") as store:
            mapper = Mapper(store, rig, config=config)
            for k, (v, T) in enumerate(views):
                obs, truth = synthetic_observations(v, T, centres, rig, np.random.default_rng([4, k]), radius=0.029)
                seen = 0 if k < 3 else 1
                result = mapper.ingest(v, [o for o, t in zip(obs, truth) if t == seen])
            return result, [f.position for f in store.fruits()]

    result, positions = run(MapperConfig(), "thesis")
    assert result.ignored == 1 and result.new == 0 and len(positions) == 1
    result, positions = run(for_fruit_size(MapperConfig(), SMALL.mean_semi_axis_m), "small")
    assert result.new == 1 and result.ignored == 0 and len(positions) == 2
    for c in centres:
        assert min(np.linalg.norm(p - c) for p in positions) < 0.01


def test_the_map_command_scales_fusion_to_the_sessions_fruit(canopy_root, tmp_path, monkeypatch):
    """`citrusmap map` gives the mapper the distances of the session's `fruit` key, and the
    defaults themselves without the key."""
    import yaml

    import fusion.mapper
    from pipeline.cli import main

    configs = []

    class Recording(fusion.mapper.Mapper):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            configs.append(self.config)

    monkeypatch.setattr(fusion.mapper, "Mapper", Recording)
    assert main(["map", str(canopy_root), "--db", str(tmp_path / "thesis.sqlite"), "--no-cloud",
                 "--views", "0"]) == 0
    assert configs == [MapperConfig()]

    root = tmp_path / "small"
    shutil.copytree(canopy_root, root)
    meta = yaml.safe_load((root / "session.yaml").read_text())
    meta["fruit"] = SMALL.to_yaml()
    (root / "session.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    assert main(["map", str(root), "--db", str(tmp_path / "small.sqlite"), "--no-cloud", "--views", "0"]) == 0
    assert configs[1] == for_fruit_size(MapperConfig(), SMALL.mean_semi_axis_m)
    assert configs[1].association.move_radius_m < 0.042
