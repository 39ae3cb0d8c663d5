"""Pure numpy geometry shared by every part: ellipses, ellipsoids, cameras, rigid transforms.

Imports numpy (and scipy's ``Rotation``) only; no I/O, no randomness.
"""
