"""From photographs to a scene: HDR merge (Debevec-Malik), cameras by COLMAP, geometry, metric
scale."""
