"""citrusmap.planning: obstacles, collision-free paths (OMPL) and picking order (TSP)."""
