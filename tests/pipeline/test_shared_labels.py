"""Two objects of one label: each object's predictor head gives its own ellipse, and the pose
tries each (the paper's one network per object) instead of one blended ellipse."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from service.geometry.ellipse import Ellipse
from service.geometry.ellipsoid import project_ellipsoids, visibility
from service.pipeline.localizer import Detection, LocalizeQuery, Localizer
from service.pipeline.models import SceneModels
from service.scene.scene_map import SceneMap, load_scene_map
from tests.fixtures import tabletop

ROOT = Path(__file__).resolve().parents[2]


class PerObjectHeads:
    """A stand-in for the ONNX predictor: head j answers the outline of object j if the box
    is object j, and a wrong shape (axes × 1.3, turned 0.4 rad) otherwise."""

    def __init__(self, scene: SceneMap, exact: Ellipse, boxes: np.ndarray, owner: list[int]):
        self.heads = {o.object_id: j for j, o in enumerate(scene.objects)}
        self.exact, self.boxes, self.owner = exact, boxes, owner

    def predict_heads(self, image_rgb: np.ndarray, boxes: np.ndarray) -> Ellipse:
        rows = []
        for box in boxes:
            k = int(np.argmin(np.abs(self.boxes - box).sum(1)))
            params = np.repeat(self.exact[k].as_params()[None], len(self.heads), 0)
            wrong = np.arange(len(self.heads)) != self.owner[k]
            params[wrong, 2:4] *= 1.3
            params[wrong, 4] += 0.4
            rows.append(params)
        return Ellipse.from_params(np.stack(rows))


def test_each_mug_gets_its_own_head_and_the_pose_is_exact() -> None:
    scene = load_scene_map(ROOT / "scene_maps" / "tabletop.json")
    labels = [scene.label(o.category_id) for o in scene.objects]
    assert labels.count("mug") == 2
    K = tabletop.CAMERA
    for view in (2, 7, 13):
        cam = tabletop.views()[view]
        proj = project_ellipsoids(scene.ellipsoids, K.K, cam)
        vis = visibility(proj, K.width, K.height)
        seen = [int(i) for i in np.flatnonzero(vis.in_image & ~vis.truncated)]
        assert sum(labels[i] == "mug" for i in seen) == 2
        exact = proj.ellipses[np.array(seen)]
        boxes = vis.box[np.array(seen)]
        fake = PerObjectHeads(scene, exact, boxes, seen)
        localizer = Localizer({"tabletop": scene},
                              models={"tabletop": SceneModels(predictor=fake)})  # type: ignore[arg-type]
        dets = tuple(Detection(labels[i], tuple(float(v) for v in b))  # type: ignore[arg-type]
                     for i, b in zip(seen, boxes, strict=True))
        result = localizer.localize(LocalizeQuery(K, dets, "tabletop",
                                                  image=np.zeros((480, 640, 3), np.uint8)))
        assert result.localized and result.world_from_cam is not None
        np.testing.assert_allclose(result.world_from_cam.t, cam.inverse().t, atol=1e-6)
        assert [e.object_id for e in result.ellipses] == [scene.objects[i].object_id
                                                          for i in seen]
        # every answered ellipse is the matched object's own head
        got = Ellipse.stack([e.ellipse for e in result.ellipses])
        np.testing.assert_allclose(got.as_params(), exact.as_params(), atol=1e-6)
