"""ARKit/ARCore poses (OpenGL world_from_cam in a y-up world) into a dataset, in one step."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.cli import main
from service.geometry.rigid import CV_FROM_GL
from service.scene.dataset import load_dataset
from service.scene.validation import DocumentError
from tests.fixtures import tabletop
from tooling.mapping.ar_poses import ZUP_FROM_YUP


def as_ar(views: list[Any], column_major: bool = False, noise: float = 0.0,
          rng: np.random.Generator | None = None) -> list[dict[str, object]]:
    """What an AR session reports for these OpenCV/z-up poses (the inverse conversion)."""
    K = tabletop.CAMERA
    out = []
    for i, cam in enumerate(views):
        R_wc_cv = cam.R.T
        M = np.eye(4)
        M[:3, :3] = ZUP_FROM_YUP.T @ R_wc_cv @ CV_FROM_GL  # y-up world, OpenGL camera axes
        M[:3, 3] = ZUP_FROM_YUP.T @ cam.origin_of_b_in_a
        if noise and rng is not None:
            M[:3, :3] += rng.normal(scale=noise, size=(3, 3))  # float32 round-off, and so on
        out.append({"file_name": f"frames/{i:03d}.jpg", "width": K.width, "height": K.height,
                    "intrinsics": [K.fx, K.fy, K.cx, K.cy],
                    "world_from_cam": (M.T if column_major else M).tolist(),
                    **({"column_major": True} if column_major else {})})
    return out


@pytest.mark.parametrize("column_major", [False, True])
def test_ar_poses_become_the_same_dataset(tmp_path: Path, column_major: bool,
                                          rng: np.random.Generator) -> None:
    views = tabletop.views()[:6]
    poses = tmp_path / "ar.json"
    poses.write_text(json.dumps(as_ar(views, column_major, noise=2e-6, rng=rng)))
    out = tmp_path / "dataset.json"
    assert main(["capture", "ar", "--poses", str(poses), "--output", str(out)]) == 0
    images = load_dataset(out)
    for image, cam in zip(images, views, strict=True):
        np.testing.assert_allclose(image.cam_from_world.R, cam.R, atol=1e-5)
        np.testing.assert_allclose(image.cam_from_world.origin_of_b_in_a,
                                   cam.origin_of_b_in_a, atol=1e-9)
        assert image.camera.fx == tabletop.CAMERA.fx


def test_bad_ar_files_say_where(tmp_path: Path) -> None:
    frames = as_ar(tabletop.views()[:3])
    frames[0]["world_from_cam"] = np.array(frames[0]["world_from_cam"]).T.tolist()  # transposed
    frames[1]["world_from_cam"][0][0] = 3.0  # type: ignore[index]  # not a rotation
    del frames[2]["intrinsics"]
    poses = tmp_path / "ar.json"
    poses.write_text(json.dumps(frames))
    with pytest.raises(DocumentError) as exc:
        from tooling.mapping.ar_poses import load_ar_poses

        load_ar_poses(poses)
    text = str(exc.value)
    assert "[0].world_from_cam" in text and "column_major" in text
    assert "[1].world_from_cam" in text and "tolerance" in text
    assert "[2].intrinsics" in text
    assert main(["capture", "ar", "--poses", str(poses), "--output",
                 str(tmp_path / "d.json")]) == 1
