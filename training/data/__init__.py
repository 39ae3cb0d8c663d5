"""Training data: crops, augmentations and targets (numpy + OpenCV; no torch needed)."""
