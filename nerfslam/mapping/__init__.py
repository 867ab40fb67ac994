"""Mappers: the hash-grid NeRF and the fusion baselines."""
