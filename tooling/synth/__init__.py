"""Synthetic scenes: posed, rendered datasets with ground truth (offline; the "synth" extra)."""
