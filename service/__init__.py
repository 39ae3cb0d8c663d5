"""Object-based camera relocalization service (3D-aware ellipses, Zins et al. 3DV 2020)."""
