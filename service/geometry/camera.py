"""Pinhole camera intrinsics, OpenCV lens distortion and projection matrices.

Pixels follow OpenCV: x right, y down, the centre of the top-left pixel at (0, 0). The
distortion model is OpenCV's ``(k1, k2, p1, p2[, k3])`` on normalized coordinates
``(x, y) = ((u - cx) / fx, (v - cy) / fy)``::

    r² = x² + y²,  radial = 1 + k1 r² + k2 r⁴ + k3 r⁶
    x_d = x radial + 2 p1 x y + p2 (r² + 2 x²)
    y_d = y radial + p1 (r² + 2 y²) + 2 p2 x y
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from service.geometry.ellipse import Ellipse, fit_ellipse
from service.geometry.rigid import Rigid3
from service.geometry.types import FloatArray, as_float_array


@dataclass(frozen=True)
class CameraIntrinsics:
    """A calibrated pinhole camera.

    Attributes:
        width, height: image size in px.
        fx, fy, cx, cy: focal lengths and principal point in px.
        distortion: OpenCV coefficients ``(k1, k2, p1, p2)`` or ``(k1, k2, p1, p2, k3)``;
            empty for an ideal pinhole.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = field(default=())

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError("camera: width and height must be > 0")
        if not (np.isfinite([self.fx, self.fy, self.cx, self.cy]).all()
                and self.fx > 0 and self.fy > 0):
            raise ValueError("camera: fx, fy must be finite and > 0; cx, cy finite")
        if len(self.distortion) not in (0, 4, 5) or not np.isfinite(self.distortion).all():
            raise ValueError("camera: distortion must be 4 or 5 finite OpenCV coefficients "
                             "(k1, k2, p1, p2[, k3])")
        object.__setattr__(self, "distortion", tuple(float(d) for d in self.distortion))

    @classmethod
    def from_K(cls, K: FloatArray, width: int, height: int,
               distortion: tuple[float, ...] = ()) -> CameraIntrinsics:
        """From a (3, 3) calibration matrix (zero skew)."""
        K = as_float_array(K, (3, 3), "K")
        if abs(K[0, 1]) > 1e-9 or not np.allclose(K[2], [0, 0, 1]):
            raise ValueError("K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
        return cls(width, height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
                   float(K[1, 2]), distortion)

    @property
    def K(self) -> FloatArray:
        """Calibration matrix (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        """Whether any distortion coefficient is non-zero."""
        return any(d != 0.0 for d in self.distortion)

    def _coefficients(self) -> tuple[float, float, float, float, float]:
        k = (*self.distortion, 0.0, 0.0, 0.0, 0.0, 0.0)
        return k[0], k[1], k[2], k[3], k[4]

    def _to_normalized(self, px: FloatArray) -> FloatArray:
        return (np.asarray(px, dtype=float) - [self.cx, self.cy]) / [self.fx, self.fy]

    def _to_pixels(self, xy: FloatArray) -> FloatArray:
        return np.asarray(xy * [self.fx, self.fy] + [self.cx, self.cy])

    def _distort_normalized(self, xy: FloatArray) -> FloatArray:
        k1, k2, p1, p2, k3 = self._coefficients()
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], -1)

    def distort_points(self, px: FloatArray) -> FloatArray:
        """Ideal (undistorted) pixels (..., 2) to the pixels the lens actually images."""
        px = as_float_array(px, (2,), "points")
        if not self.has_distortion:
            return px.copy()
        return self._to_pixels(self._distort_normalized(self._to_normalized(px)))

    def undistort_points(self, px: FloatArray, iterations: int = 20) -> FloatArray:
        """Observed pixels (..., 2) to ideal pinhole pixels with the same ``K``.

        Inverts the distortion by Newton's method on the normalized coordinates (2×2 Jacobian
        by central differences of the closed-form model), starting at the distorted point.
        Converges to ~1e-12 px within the model's invertible region.
        """
        px = as_float_array(px, (2,), "points")
        if not self.has_distortion:
            return px.copy()
        target = self._to_normalized(px)
        xy = target.copy()
        h = 1e-7
        for _ in range(iterations):
            r = self._distort_normalized(xy) - target
            if np.max(np.abs(r), initial=0.0) < 1e-15:
                break
            jx = (self._distort_normalized(xy + [h, 0]) - self._distort_normalized(xy - [h, 0]))
            jy = (self._distort_normalized(xy + [0, h]) - self._distort_normalized(xy - [0, h]))
            J = np.stack([jx, jy], -1) / (2 * h)  # (..., 2, 2): d(out_i)/d(in_j)
            xy = xy - np.linalg.solve(J, r[..., None])[..., 0]
        return self._to_pixels(xy)

    def distortion_problem(self, n_border: int = 32, n_steps: int = 32) -> str | None:
        """Why the distortion cannot be inverted over the frame, or None when it can.

        The model must map ideal to observed pixels one-to-one over the whole image: every
        border pixel must undistort (Newton converging, the round trip back within 1e-3 px)
        and the Jacobian of the distortion must stay positive (no fold) on every ray from the
        principal point to the border's ideal position. Coefficients past that (k1 ≤ −1.5
        for a 90° lens, |p1| ≥ 1, ±1e300...) describe no lens this frame can come from.
        """
        if not self.has_distortion:
            return None
        w, h = self.width - 1.0, self.height - 1.0
        t = np.linspace(0.0, 1.0, n_border, endpoint=False)
        border = np.concatenate([np.stack([t * w, 0 * t], -1), np.stack([w + 0 * t, t * h], -1),
                                 np.stack([w - t * w, h + 0 * t], -1),
                                 np.stack([0 * t, h - t * h], -1)])
        with np.errstate(all="ignore"):
            ideal = self.undistort_points(border, iterations=50)
            back = self.distort_points(ideal)
            if not (np.isfinite(ideal).all() and np.isfinite(back).all()):
                return "distortion cannot be inverted at the image border"
            if np.max(np.abs(back - border)) > 1e-3:
                return "distortion cannot be inverted at the image border (no convergence)"
            rays = self._to_normalized(ideal)[None] * np.linspace(0, 1, n_steps)[:, None, None]
            step = 1e-6
            jx = (self._distort_normalized(rays + [step, 0])
                  - self._distort_normalized(rays - [step, 0])) / (2 * step)
            jy = (self._distort_normalized(rays + [0, step])
                  - self._distort_normalized(rays - [0, step])) / (2 * step)
            det = jx[..., 0] * jy[..., 1] - jx[..., 1] * jy[..., 0]
        if not (np.isfinite(det).all() and det.min() > 0):
            return "distortion folds the image (not one-to-one inside the frame)"
        return None

    def undistort_ellipse(self, ellipse: Ellipse, n_samples: int = 64) -> Ellipse:
        """An observed image ellipse expressed in ideal pinhole pixels (approximation).

        Distortion does not map ellipses to ellipses. This samples ``n_samples`` boundary
        points, undistorts them and fits a conic by least squares (:func:`fit_ellipse`); the
        residual is the curvature that distortion adds inside one object's outline.
        Works on one ellipse (shape ``()``) or a batch of shape (N,).
        """
        if not self.has_distortion:
            return ellipse
        if ellipse.shape == ():
            return fit_ellipse(self.undistort_points(ellipse.sample(n_samples)))
        return Ellipse.stack([self.undistort_ellipse(ellipse[i], n_samples)
                              for i in range(len(ellipse))])

    def project(self, x_in_cam: FloatArray) -> FloatArray:
        """Project camera-frame points (..., 3) to ideal pixels (..., 2) (no distortion)."""
        x = as_float_array(x_in_cam, (3,), "points")
        return self._to_pixels(x[..., :2] / x[..., 2:3])


def projection_matrix(K: FloatArray, cam_from_world: Rigid3) -> FloatArray:
    """``P = K [R | t]`` (3, 4) for a ``cam_from_world`` pose."""
    return np.asarray(as_float_array(K, (3, 3), "K") @ cam_from_world.matrix3x4())
