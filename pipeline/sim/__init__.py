"""Canopy simulator: scenes of fruit, leaves and branches rendered into capture sessions.

Public API (see ``docs/simulator.md``)::

    simulate_session(name, seed, out_dir, overwrite=False, **overrides) -> Path
    build_scenario(name, seed=0, **overrides) -> ScenarioSpec
    shortfall_warning(spec) -> str | None   # a crowded canopy placed fewer fruit than asked
    render_view(scene, rig, world_T_left, rng_or_seed) -> RenderedView
    append_view(session_dir, scene, world_T_left, ...) -> (view_id, RenderedView)
    Scene.without(fruit_ids), Scene.with_displacements({fruit_id: offset})
    check_numbers(seed, fruits, views, scale, error)  # against MAX_FRUITS, MAX_VIEWS, SCALE_RANGE

The limits are imported at once; everything else on first use, so that the command-line parsers,
which show the limits in their ``--help``, do not load NumPy and OpenCV (``pipeline/cli.py``).
"""
from __future__ import annotations

import importlib

from .limits import MAX_FRUITS, MAX_VIEWS, SCALE_RANGE, check_numbers

# public name -> submodule that defines it
_LAZY = {
    **dict.fromkeys(("RenderedView", "fruit_visibility", "render_view"), "render"),
    **dict.fromkeys(("SCENARIOS", "ScenarioSpec", "SimulationError", "build_scenario", "describe",
                     "scaled_rig", "shortfall_warning"), "scenarios"),
    **dict.fromkeys(("BLOCK", "NOT_FRUIT", "Backdrop", "Block", "Branch", "Fruit", "Leaf", "Lighting",
                     "Scene"), "scene"),
    **dict.fromkeys(("append_view", "read_true_poses", "read_view_visibility", "scenario_of_session",
                     "simulate_session", "write_scenario", "write_scene_ground_truth"), "writer"),
}


_SUBMODULES = ("render", "scenarios", "scene", "writer")


def __getattr__(name):
    if name in _SUBMODULES:  # ``pipeline.sim.writer`` after a bare ``import pipeline.sim``, as before
        return importlib.import_module(f".{name}", __name__)
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # once: later look-ups (and monkeypatch) see a plain attribute
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY) | set(_SUBMODULES))


__all__ = ["SCENARIOS", "ScenarioSpec", "SimulationError", "build_scenario", "describe", "shortfall_warning",
           "scaled_rig",
           "RenderedView", "render_view", "fruit_visibility", "Scene", "Fruit", "Leaf", "Branch", "Block",
           "Backdrop", "Lighting", "NOT_FRUIT", "BLOCK", "simulate_session", "write_scenario", "append_view",
           "scenario_of_session", "read_true_poses", "read_view_visibility", "write_scene_ground_truth",
           "MAX_FRUITS", "MAX_VIEWS", "SCALE_RANGE", "check_numbers"]
