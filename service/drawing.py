"""Ellipses drawn over a frame: ``reloc localize --draw`` and the toolchain's ``map show``.

OpenCV's sub-pixel drawing (coordinates in 1/16 px), anti-aliased, each outline labelled.
"""

from __future__ import annotations

import cv2
import numpy as np

from service.geometry.ellipse import Ellipse
from service.geometry.types import FloatArray

#: Sub-pixel drawing: coordinates in 1/2^SHIFT px.
SHIFT = 4


def point(p: FloatArray) -> tuple[int, int]:
    """An image point (x, y) px as OpenCV's fixed-point drawing coordinates."""
    return round(float(p[0]) * (1 << SHIFT)), round(float(p[1]) * (1 << SHIFT))


def draw_ellipses(canvas: np.ndarray, ellipses: Ellipse, labels: list[str],
                  colors: list[tuple[int, int, int]], thickness: int = 2) -> None:
    """Draw ellipses (N,) with their labels onto a BGR image (H, W, 3), in place."""
    for i in range(len(ellipses)):
        e = ellipses[i]
        if not e.valid:
            continue
        axes = (round(float(e.axes[0]) * (1 << SHIFT)), round(float(e.axes[1]) * (1 << SHIFT)))
        cv2.ellipse(canvas, point(e.center), axes, float(np.degrees(float(e.angle))), 0, 360,
                    colors[i], thickness, cv2.LINE_AA, SHIFT)
        org = (int(e.center[0]) + 4, int(e.center[1]) - 4)
        cv2.putText(canvas, labels[i], org, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3,
                    cv2.LINE_AA)
        cv2.putText(canvas, labels[i], org, cv2.FONT_HERSHEY_SIMPLEX, 0.5, colors[i], 1,
                    cv2.LINE_AA)
