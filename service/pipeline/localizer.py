"""The localization use case: from a frame's detections to a pose report, per scene.

Entry modes (``conventions.md``):

* client **ellipses**: only the pose runs;
* client **boxes**: the ellipse predictor runs on the boxes — or, with
  ``ellipse_mode="inscribed"``, the axis-aligned ellipse inscribed in each box is used (the
  paper's baseline);
* an **image** alone: the detector runs first.

The detector and predictor arrive with the learning issue; until a scene has them, the modes
that need them fail with a clear error (``no_detector``, ``no_predictor``) instead of guessing.
Requests are handled statelessly: a :class:`Localizer` only holds the loaded scenes.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from service.geometry.camera import CameraIntrinsics
from service.geometry.ellipse import Ellipse
from service.geometry.rigid import CV_FROM_GL, Rigid3
from service.geometry.types import FloatArray
from service.pose.estimate import estimate_pose
from service.pose.types import PoseOptions, PoseProblem, PoseReport
from service.scene.scene_map import SceneMap


class EllipseMode(StrEnum):
    """Where the ellipses of box detections come from."""

    PREDICTED = "predicted"
    INSCRIBED = "inscribed"


class CameraAxes(StrEnum):
    """Camera axes of the orientation prior and of the returned pose."""

    OPENCV = "opencv"
    OPENGL = "opengl"


class LocalizeError(Exception):
    """A request the pipeline cannot serve; ``code`` is stable, ``kind`` maps to a status.

    Kinds: ``not_found`` (unknown scene), ``invalid`` (values that cannot be used),
    ``unsupported`` (the scene lacks the model the request needs).
    """

    def __init__(self, code: str, message: str, kind: str = "invalid") -> None:
        super().__init__(message)
        self.code, self.message, self.kind = code, message, kind


@dataclass(frozen=True)
class Detection:
    """One detection of a request: a label with a box and/or an ellipse (px, as observed)."""

    label: str
    box: tuple[float, float, float, float] | None = None
    ellipse: Ellipse | None = None
    score: float | None = None


@dataclass(frozen=True)
class LocalizeQuery:
    """A request, already validated at the edge (types, ranges, limits).

    Attributes:
        camera: intrinsics (with distortion, if any) of the frame.
        detections: the client's detections, or None when an image must be detected.
        scene: scene name; may be None when exactly one scene is loaded.
        orientation: ``world_from_cam`` rotation prior (3, 3) in ``camera_axes``.
        camera_axes: axes of the prior and of the returned pose.
        ellipse_mode: predicted or inscribed ellipses for box detections.
        image: decoded frame (H, W[, C]) uint8, when the client sent one.
    """

    camera: CameraIntrinsics
    detections: tuple[Detection, ...] | None
    scene: str | None = None
    orientation: FloatArray | None = None
    camera_axes: CameraAxes = CameraAxes.OPENCV
    ellipse_mode: EllipseMode = EllipseMode.PREDICTED
    image: np.ndarray | None = None


@dataclass(frozen=True)
class LocalizedEllipse:
    """One detection of the answer, with the ellipse used and its match."""

    label: str
    score: float | None
    box: tuple[float, float, float, float]
    ellipse: Ellipse
    object_id: int | None
    inlier: bool


@dataclass(frozen=True)
class LocalizeResult:
    """The answer to a query (a pose or the reason there is none)."""

    scene: str
    report: PoseReport
    world_from_cam: Rigid3 | None
    ellipses: tuple[LocalizedEllipse, ...]
    timings_ms: dict[str, float] = field(default_factory=dict)

    @property
    def localized(self) -> bool:
        """Whether a pose was found."""
        return self.report.success


class Localizer:
    """Serves queries against a fixed set of loaded scenes (thread-safe: no mutable state)."""

    def __init__(self, scenes: Mapping[str, SceneMap], options: PoseOptions | None = None
                 ) -> None:
        self.scenes = dict(scenes)
        self.options = options or PoseOptions()
        self.options.validate()

    def scene(self, name: str | None) -> SceneMap:
        """The scene a query refers to (by name, or the only one)."""
        if name is None:
            if len(self.scenes) == 1:
                return next(iter(self.scenes.values()))
            raise LocalizeError("scene_required", "several scenes are loaded: name one with "
                                f"'scene' ({', '.join(sorted(self.scenes))})")
        if name not in self.scenes:
            raise LocalizeError("unknown_scene", f"no scene named {name!r} is loaded",
                                "not_found")
        return self.scenes[name]

    def localize(self, query: LocalizeQuery) -> LocalizeResult:
        """Run the stages the query needs and estimate the pose."""
        scene = self.scene(query.scene)
        timings: dict[str, float] = {}
        start = time.perf_counter()
        if query.detections is None:
            raise LocalizeError("no_detector", f"scene {scene.name!r} has no detector model: "
                                "send detections (boxes or ellipses) with the request",
                                "unsupported")
        ellipses = self._ellipses(scene, query)
        timings["ellipses"] = 1e3 * (time.perf_counter() - start)
        start = time.perf_counter()
        report = self._pose(scene, query, ellipses)
        timings["pose"] = 1e3 * (time.perf_counter() - start)
        return self._result(scene, query, ellipses, report, timings)

    def _ellipses(self, scene: SceneMap, query: LocalizeQuery) -> Ellipse:
        """The observed ellipse of every detection (px, as in the image)."""
        assert query.detections is not None
        out = []
        for i, det in enumerate(query.detections):
            if det.ellipse is not None:
                out.append(det.ellipse)
            elif det.box is None:
                raise LocalizeError("invalid_detection", f"detections[{i}]: needs a box or an "
                                    "ellipse")
            elif query.ellipse_mode is EllipseMode.INSCRIBED:
                out.append(Ellipse.inscribed_in_box(np.array(det.box)))
            else:
                raise LocalizeError("no_predictor", f"scene {scene.name!r} has no ellipse "
                                    "predictor: send ellipses, or boxes with ellipse_mode "
                                    "'inscribed'", "unsupported")
        if not out:
            return Ellipse(np.zeros((0, 2)), np.ones((0, 2)), np.zeros(0))
        return Ellipse.stack(out)

    def _pose(self, scene: SceneMap, query: LocalizeQuery, ellipses: Ellipse) -> PoseReport:
        assert query.detections is not None
        label_to_category = {label: cid for cid, label in scene.category_id_to_label.items()}
        labels = np.array([label_to_category.get(d.label, -1) for d in query.detections],
                          dtype=np.int64)
        camera = query.camera
        ideal = camera.undistort_ellipse(ellipses) if len(ellipses) else ellipses
        problem = PoseProblem(ideal, labels, scene.ellipsoids, scene.category_ids, camera.K,
                              scene.up)
        prior = query.orientation
        if prior is not None and query.camera_axes is CameraAxes.OPENGL:
            prior = prior @ CV_FROM_GL
        return estimate_pose(problem, self.options, prior)

    def _result(self, scene: SceneMap, query: LocalizeQuery, ellipses: Ellipse,
                report: PoseReport, timings: dict[str, float]) -> LocalizeResult:
        assert query.detections is not None
        world_from_cam = report.cam_from_world.inverse() if report.success else None
        if world_from_cam is not None and query.camera_axes is CameraAxes.OPENGL:
            world_from_cam = Rigid3(world_from_cam.R @ CV_FROM_GL, world_from_cam.t)
        ids = scene.object_ids
        out = []
        for i, det in enumerate(query.detections):
            e = ellipses[i]
            box = det.box if det.box is not None else tuple(float(v) for v in e.box())
            match = int(report.matches[i])
            out.append(LocalizedEllipse(det.label, det.score, (box[0], box[1], box[2], box[3]),
                                        e, int(ids[match]) if match >= 0 else None,
                                        bool(report.inlier_mask[i])))
        return LocalizeResult(scene.name, report, world_from_cam, tuple(out), timings)
