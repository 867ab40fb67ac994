"""Volumetric fusion baselines: TSDF-Fusion and sigma-Fusion."""
