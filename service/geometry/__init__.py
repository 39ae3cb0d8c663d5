"""The geometry shared by every part: ellipses, ellipsoids, cameras, rigid transforms.

numpy and scipy (``Rotation``), and numba for the compiled kernels of the hot loops
(:mod:`service.geometry.jit`); no I/O, no randomness, nothing of the layers above.
"""
