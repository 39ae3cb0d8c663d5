"""Offline scene-map building: reconstruction from boxed views, annotation by reprojection."""
