"""Canopy simulator: scenes of fruit, leaves and branches rendered into capture sessions.

Public API (see ``docs/simulator.md``)::

    simulate_session(name, seed, out_dir, overwrite=False, **overrides) -> Path
    build_scenario(name, seed=0, **overrides) -> ScenarioSpec
    render_view(scene, rig, world_T_left, rng_or_seed) -> RenderedView
    append_view(session_dir, scene, world_T_left, ...) -> (view_id, RenderedView)
    Scene.without(fruit_ids), Scene.with_displacements({fruit_id: offset})
"""
from .render import RenderedView, fruit_visibility, render_view
from .scenarios import SCENARIOS, ScenarioSpec, SimulationError, build_scenario, describe, scaled_rig
from .scene import BLOCK, NOT_FRUIT, Backdrop, Block, Branch, Fruit, Leaf, Lighting, Scene
from .writer import (append_view, read_true_poses, read_view_visibility, scenario_of_session, simulate_session,
                     write_scenario, write_scene_ground_truth)

__all__ = ["SCENARIOS", "ScenarioSpec", "SimulationError", "build_scenario", "describe", "scaled_rig",
           "RenderedView", "render_view", "fruit_visibility", "Scene", "Fruit", "Leaf", "Branch", "Block",
           "Backdrop", "Lighting", "NOT_FRUIT", "BLOCK", "simulate_session", "write_scenario", "append_view",
           "scenario_of_session", "read_true_poses", "read_view_visibility", "write_scene_ground_truth"]
