"""Hash-grid neural radiance field mapper (paper Sec. 3.2): encoding, field, sampling, rendering, losses."""
