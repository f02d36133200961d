"""citrusmap.fusion: the GTSAM factor graph, data association and the persistent map store."""
