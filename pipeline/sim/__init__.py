"""Canopy simulator: scenes of fruit, leaves and branches rendered into capture sessions."""
