"""citrusmap.pipeline: rig, capture sessions, simulator, and images → per-view fruit estimates.

Frame conventions (written down once, followed everywhere) are in :mod:`pipeline.frames`.
"""
