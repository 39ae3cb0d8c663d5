"""Camera poses from AR sessions (ARKit, ARCore) into a posed-image dataset, in one step.

AR frameworks report, per frame, ``world_from_cam`` as a 4×4 matrix in OpenGL camera axes
(x right, y up, z backward) in a y-up world (gravity along −y), and the intrinsics. The
input is a JSON list of::

    {"file_name": "frames/000.jpg", "width": 1920, "height": 1440,
     "intrinsics": [fx, fy, cx, cy],                  (or "K": 3×3)
     "world_from_cam": [[...4] × 4]}                  (row-major; column-major with
                                                        "column_major": true, as ARKit's
                                                        simd_float4x4 prints)

Each pose becomes ``cam_from_world`` in OpenCV camera axes (x right, y down, z forward) in
the project's z-up world: ``x_zup = (x, −z, y)`` of the y-up point (a +90° turn about x, so
the AR world's up is the map's ``[0, 0, 1]``). Bad entries are reported with their path:
an empty list, frames named twice or outside the capture's folder, ``column_major`` that is
not a boolean, focal lengths no camera has.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from service.geometry.camera import CameraIntrinsics
from service.geometry.rigid import CV_FROM_GL, Rigid3
from service.scene.dataset import (
    PosedImage,
    camera_from_K,
    image_header,
    image_path,
    nearest_rotation,
    unique_names,
)
from service.scene.validation import Checker, read_json

#: ``x_zup = ZUP_FROM_YUP @ x_yup``: the y-up world turned so that its up is +z.
ZUP_FROM_YUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def ar_pose_to_cam_from_world(world_from_cam_gl: np.ndarray, R_fixed: np.ndarray) -> Rigid3:
    """``cam_from_world`` (OpenCV axes, z-up world) of an AR ``world_from_cam`` (4×4).

    ``R_fixed`` is the matrix's rotation block made exactly orthonormal.
    """
    R_wc = ZUP_FROM_YUP @ R_fixed @ CV_FROM_GL  # OpenCV camera axes, z-up world
    centre = ZUP_FROM_YUP @ world_from_cam_gl[:3, 3]
    return Rigid3(R_wc.T, -R_wc.T @ centre)


def parse_ar_poses(data: Any, base_dir: Path) -> list[PosedImage]:
    """The posed images of an AR pose list (see the module)."""
    check = Checker()
    out: list[PosedImage] = []
    if not isinstance(data, list) or not data:
        check.fail("must be a non-empty JSON list of frames")
    for i, entry in enumerate(data if isinstance(data, list) else []):
        with check.at(i):
            image = _frame(check, entry, base_dir)
            if image is not None:
                out.append(image)
    unique_names(check, out)
    check.raise_if_any("AR poses")
    return out


def _frame(check: Checker, entry: Any, base_dir: Path) -> PosedImage | None:
    if not isinstance(entry, dict):
        check.fail("must be an object")
        return None
    name, width, height = image_header(check, entry)
    if name is not None and (Path(name).is_absolute() or ".." in Path(name).parts):
        with check.at("file_name"):
            check.fail("must name a frame inside the capture's folder (no '..', not absolute)")
        name = None
    camera = None if width is None or height is None else _intrinsics(check, entry, width,
                                                                        height)
    with check.at("world_from_cam"):
        matrix = check.matrix(entry.get("world_from_cam"), 4, 4)
    pose = None
    column_major = entry.get("column_major", False)
    if not isinstance(column_major, bool):
        with check.at("column_major"):
            check.fail("must be true or false")
        matrix = None
    if matrix is not None:
        M = np.asarray(matrix, float)
        if column_major:
            M = M.T
        with check.at("world_from_cam"):
            if not np.allclose(M[3], [0, 0, 0, 1], atol=1e-6):
                check.fail("the last row must be [0, 0, 0, 1] (is the matrix column-major? "
                           "say \"column_major\": true)")
            else:
                R, _ = nearest_rotation(check, M[:3, :3])
                if R is not None:
                    pose = ar_pose_to_cam_from_world(M, R)
    if name is None or camera is None or pose is None:
        return None
    return PosedImage(name, image_path(name, base_dir), camera, pose)


def _intrinsics(check: Checker, entry: dict[str, Any], width: int, height: int
                ) -> CameraIntrinsics | None:
    """The frame's intrinsics, from ``K`` or ``intrinsics [fx, fy, cx, cy]``."""
    key = "K" if "K" in entry else "intrinsics"
    with check.at(key):
        if key == "K":
            K = check.matrix(entry["K"], 3, 3)
        else:
            values = check.vector(entry.get("intrinsics"), 4)
            K = None if values is None else [[values[0], 0.0, values[2]],
                                             [0.0, values[1], values[3]], [0.0, 0.0, 1.0]]
        return None if K is None else camera_from_K(check, np.asarray(K, float), width,
                                                     height)


def load_ar_poses(path: str | Path) -> list[PosedImage]:
    """Read an AR pose list (file names relative to its folder)."""
    path = Path(path)
    return parse_ar_poses(read_json(path), path.parent)
