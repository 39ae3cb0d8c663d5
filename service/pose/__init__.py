"""Camera pose from ellipse–ellipsoid correspondences (the paper's pose-computation block).

Minimal solvers in :mod:`service.pose.solvers`, a generic RANSAC loop in
:mod:`service.pose.ransac`, IoU scoring, refinement, and :func:`service.pose.estimate.estimate_pose`
which picks the solver from what the frame offers. Imports :mod:`service.geometry` only.
"""
