"""The localization use case: from a frame's detections to a pose report, per scene.

Entry modes (``docs/conventions.md``):

* client **ellipses**: only the pose runs;
* client **boxes**: the ellipse predictor runs on the boxes — or, with
  ``ellipse_mode="inscribed"``, the axis-aligned ellipse inscribed in each box is used (the
  paper's baseline);
* an **image** alone: the scene's detector runs first, then the predictor on its boxes.

Boxes are cropped from the frame as it was taken (distorted, if the camera has distortion);
the ellipses, observed or predicted, are undistorted before the pose. A scene without the
model a mode needs fails with a clear error (``no_detector``, ``no_predictor``) instead of
guessing. Requests are handled statelessly: a :class:`Localizer` only holds the loaded
scenes and their models (ONNX sessions are safe to call from several threads).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from enum import StrEnum

import numpy as np

from service.geometry.camera import CameraIntrinsics
from service.geometry.ellipse import Ellipse
from service.geometry.rigid import CV_FROM_GL, Rigid3
from service.geometry.types import FloatArray
from service.inference.detector import Detections
from service.inference.preprocess import to_rgb
from service.pipeline.models import SceneModels
from service.pose.estimate import estimate_pose
from service.pose.session import (
    MAX_ORIENTATION_STD_DEG,
    MAX_POSITION_STD_M,
    SessionFrame,
    SessionReport,
    align_session,
)
from service.pose.types import (
    IntArray,
    LocationPrior,
    PoseOptions,
    PoseProblem,
    PoseReport,
)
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


def box_detections(found: Detections) -> tuple[Detection, ...]:
    """A detector's output as a request's detections (boxes with scores, best first)."""
    return tuple(Detection(label, (float(b[0]), float(b[1]), float(b[2]), float(b[3])),
                           None, float(score))
                 for b, score, label in zip(found.boxes, found.scores, found.labels,
                                            strict=True))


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
        orientation_sigma_deg: spread of the prior; 0 holds it exact, > 0 lets the pose
            refine the rotation within about that spread.
        gravity: (3,) gravity (down) in the camera frame of ``camera_axes``, any norm.
        location: where the camera is known to be (map frame).
    """

    camera: CameraIntrinsics
    detections: tuple[Detection, ...] | None
    scene: str | None = None
    orientation: FloatArray | None = None
    camera_axes: CameraAxes = CameraAxes.OPENCV
    ellipse_mode: EllipseMode = EllipseMode.PREDICTED
    image: np.ndarray | None = None
    orientation_sigma_deg: float = 0.0
    gravity: FloatArray | None = None
    location: LocationPrior | None = None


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
    warnings: tuple[str, ...] = ()

    @property
    def localized(self) -> bool:
        """Whether a pose was found."""
        return self.report.success


@dataclass(frozen=True)
class SessionFrameQuery:
    """One frame of an AR session, validated at the edge.

    Attributes:
        camera: the frame's intrinsics.
        session_from_camera: the tracker's camera pose (``x_session = R x_cam + t``), the
            camera in the session's ``camera_axes``.
        detections: the client's detections, or None when the image must be detected.
        image: the decoded frame, when sent.
    """

    camera: CameraIntrinsics
    session_from_camera: Rigid3
    detections: tuple[Detection, ...] | None = None
    image: np.ndarray | None = None


@dataclass(frozen=True)
class SessionQuery:
    """An AR session: frames tracked in one session frame, to align to one scene's map.

    Attributes:
        frames: 1 to 16 frames, oldest first (the last one's pose is answered).
        scene: scene name; may be None when exactly one scene is loaded.
        camera_axes: axes of every camera pose in and out.
        session_up: (3,) the session frame's up (4 degrees of freedom), or None (6).
        ellipse_mode: predicted or inscribed ellipses for box detections.
        location: where the last camera is known to be (map frame): an answer outside it
            is refused (``prior_inconsistent``).
        max_position_std_m: an answer whose last camera's position spread (1 sigma, m) is
            larger is refused (``insufficient_evidence``).
        max_orientation_std_deg: the same for its rotation's (deg).
    """

    frames: tuple[SessionFrameQuery, ...]
    scene: str | None = None
    camera_axes: CameraAxes = CameraAxes.OPENCV
    session_up: FloatArray | None = None
    ellipse_mode: EllipseMode = EllipseMode.PREDICTED
    location: LocationPrior | None = None
    max_position_std_m: float = MAX_POSITION_STD_M
    max_orientation_std_deg: float = MAX_ORIENTATION_STD_DEG


@dataclass(frozen=True, eq=False)
class PreparedFrame:
    """A session frame after its networks ran: what the alignment needs, and the answer's parts.

    Attributes:
        scene: the map it was prepared against (a reload makes it stale).
        frame: the pose stage's frame (OpenCV axes).
        detections: the frame's detections.
        ellipses: the observed ellipse of each (D,).
        per_object: the predicted ellipse of each for each object (D, M), when a label is
            shared (see :meth:`Localizer._ellipses`).
        timings_ms: what its stages cost.
    """

    scene: SceneMap
    frame: SessionFrame
    detections: tuple[Detection, ...]
    ellipses: Ellipse
    per_object: Ellipse | None
    timings_ms: dict[str, float]


@dataclass(frozen=True)
class SessionResult:
    """The answer to a session: the alignment, the last frame's pose, every frame's ellipses.

    Attributes:
        scene: the scene's name.
        report: the pose stage's report.
        map_from_session: ``x_map = R x_session + t``; None when not aligned.
        world_from_cam: the last frame's camera pose in the map (``camera_axes``), or None.
        frames: per frame, its detections with the ellipse used, match and inlier flag.
        timings_ms: per stage, summed over the frames.
        warnings: as for one frame.
    """

    scene: str
    report: SessionReport
    map_from_session: Rigid3 | None
    world_from_cam: Rigid3 | None
    frames: tuple[tuple[LocalizedEllipse, ...], ...]
    timings_ms: dict[str, float] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    @property
    def localized(self) -> bool:
        """Whether the session was aligned."""
        return self.report.success


class Localizer:
    """Serves queries against a fixed set of loaded scenes (thread-safe: no mutable state).

    Args:
        scenes: scene maps by name.
        options: pose estimation options.
        models: the loaded models of the scenes that have some, by scene name.
    """

    def __init__(self, scenes: Mapping[str, SceneMap], options: PoseOptions | None = None,
                 models: Mapping[str, SceneModels] | None = None) -> None:
        self.scenes = dict(scenes)
        self.options = options or PoseOptions()
        self.options.validate()
        self.models = dict(models or {})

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
        detections, ellipses, per_object = self._networks(
            scene, query.camera, query.detections, query.image, query.ellipse_mode, timings)
        start = time.perf_counter()
        report = self._pose(scene, query, detections, ellipses, per_object)
        timings["pose"] = 1e3 * (time.perf_counter() - start)
        if per_object is not None:  # answer with the ellipse of the object each one matched
            match = np.maximum(report.matches, 0)
            ellipses = per_object[np.arange(len(match)), match]
        return self._result(scene, query, detections, ellipses, report, timings)

    def prepare_frame(self, query: SessionQuery, frame: SessionFrameQuery) -> PreparedFrame:
        """One session frame through the networks (detector, predictor) to its pose problem."""
        scene = self.scene(query.scene)
        timings: dict[str, float] = {}
        detections, ellipses, per_object = self._networks(
            scene, frame.camera, frame.detections, frame.image, query.ellipse_mode, timings)
        S = frame.session_from_camera
        if query.camera_axes is CameraAxes.OPENGL:
            S = Rigid3(S.R @ CV_FROM_GL, S.t)
        problem = _problem(scene, frame.camera, detections, ellipses, per_object)
        return PreparedFrame(scene, SessionFrame(problem, S), detections, ellipses, per_object,
                             timings)

    def _networks(self, scene: SceneMap, camera: CameraIntrinsics,
                  detections: tuple[Detection, ...] | None, image: np.ndarray | None,
                  mode: EllipseMode, timings: dict[str, float]
                  ) -> tuple[tuple[Detection, ...], Ellipse, Ellipse | None]:
        """A frame's detections (the detector's when None) and their ellipses.

        The ellipses are those of :meth:`_ellipses`; the stages' times go into ``timings``.
        """
        models = self.models.get(scene.name, SceneModels())
        rgb = None
        if image is not None:
            try:
                rgb = to_rgb(image)
            except ValueError as exc:
                raise LocalizeError("unsupported_image", str(exc)) from exc
        if detections is None:
            detections = self._detect(scene, models, rgb, timings)
        start = time.perf_counter()
        ellipses, per_object = self._ellipses(scene, models, camera, mode, detections, rgb)
        timings["ellipses"] = 1e3 * (time.perf_counter() - start)
        return detections, ellipses, per_object

    def align(self, query: SessionQuery, prepared: list[PreparedFrame]) -> SessionResult:
        """The session's alignment from its prepared frames (oldest first).

        Raises:
            LocalizeError: ``scene_changed`` when a frame was prepared against another map
                than the scene's current one (a reload in between).
        """
        scene = self.scene(query.scene)
        if any(p.scene is not scene for p in prepared):
            raise LocalizeError("scene_changed", f"scene {scene.name!r} was reloaded while "
                                "the session's frames were prepared: send them again")
        start = time.perf_counter()
        report = align_session([p.frame for p in prepared], query.session_up, self.options,
                               query.location, query.max_position_std_m,
                               query.max_orientation_std_deg)
        timings = {k: sum(p.timings_ms.get(k, 0.0) for p in prepared)
                   for k in ("detect", "ellipses") if any(k in p.timings_ms for p in prepared)}
        timings["pose"] = 1e3 * (time.perf_counter() - start)
        last = report.last_cam_from_map
        world_from_cam = last.inverse() if report.success and last is not None else None
        if world_from_cam is not None and query.camera_axes is CameraAxes.OPENGL:
            world_from_cam = Rigid3(world_from_cam.R @ CV_FROM_GL, world_from_cam.t)
        frames = []
        for i, p in enumerate(prepared):
            matches = report.matches[i] if report.success else np.full(len(p.detections), -1)
            ellipses = p.ellipses
            if p.per_object is not None:  # the ellipse of the object each one matched
                ellipses = p.per_object[np.arange(len(matches)), np.maximum(matches, 0)]
            frames.append(_localized(scene, p.detections, ellipses, matches, matches >= 0))
        warnings = sorted({w for p in prepared for w in _label_warnings(scene, p.detections)})
        return SessionResult(scene.name, report, report.map_from_session if report.success
                             else None, world_from_cam, tuple(frames), timings, tuple(warnings))

    def localize_session(self, query: SessionQuery) -> SessionResult:
        """Every frame through the networks, then the alignment (:meth:`align`)."""
        return self.align(query, [self.prepare_frame(query, f) for f in query.frames])

    @staticmethod
    def _detect(scene: SceneMap, models: SceneModels, rgb: np.ndarray | None,
                timings: dict[str, float]) -> tuple[Detection, ...]:
        """The scene detector's boxes on the frame."""
        if rgb is None:
            raise LocalizeError("image_required", "send an image, or detections (boxes or "
                                "ellipses)")
        if models.detector is None:
            raise LocalizeError("no_detector", f"scene {scene.name!r} has no detector model: "
                                "send detections (boxes or ellipses) with the image",
                                "unsupported")
        start = time.perf_counter()
        found = models.detector.detect(rgb)
        timings["detect"] = 1e3 * (time.perf_counter() - start)
        return box_detections(found)

    def _ellipses(self, scene: SceneMap, models: SceneModels, camera: CameraIntrinsics,
                  mode: EllipseMode, detections: tuple[Detection, ...], rgb: np.ndarray | None
                  ) -> tuple[Ellipse, Ellipse | None]:
        """The observed ellipse of every detection (D,) and, when needed, per object (D, M).

        The per-object ellipses exist when the predictor ran on a label that several objects
        share: each object's head gives its own 3D-aware ellipse for the box, and the pose
        layer tries each (the paper's one network per object). Otherwise None.
        """
        out: list[Ellipse | None] = []
        to_predict = []
        for i, det in enumerate(detections):
            if det.ellipse is not None:
                out.append(det.ellipse)
            elif det.box is None:
                raise LocalizeError("invalid_detection", f"detections[{i}]: needs a box or an "
                                    "ellipse")
            elif (mode is EllipseMode.INSCRIBED
                  or not self._has_head(scene, models, det.label)
                  or not predictable(det.box, camera)):
                out.append(Ellipse.inscribed_in_box(np.array(det.box)))
            else:
                out.append(None)
                to_predict.append(i)
        if not out:
            return Ellipse(np.zeros((0, 2)), np.ones((0, 2)), np.zeros(0)), None
        if not to_predict:
            return Ellipse.stack([e for e in out if e is not None]), None
        heads = self._predict(scene, models, [detections[i] for i in to_predict], rgb)
        heads = _inscribed_where_invalid(heads, [detections[i] for i in to_predict])
        assert models.predictor is not None  # _predict checked it
        head_of = models.predictor.heads
        ids = [o.object_id for o in scene.objects]
        labels = [scene.label(o.category_id) for o in scene.objects]
        shared = False
        rows: list[FloatArray] = []
        for k, i in enumerate(to_predict):
            mine = [j for j, m in enumerate(ids) if labels[j] == detections[i].label
                    and m in head_of]
            shared |= len(mine) > 1
            first = heads[k, head_of[ids[mine[0]]]]
            out[i] = first
            row = np.repeat(first.as_params()[None], len(ids), 0)
            for j in mine:
                row[j] = heads[k, head_of[ids[j]]].as_params()
            rows.append(row)
        ellipses = Ellipse.stack([e for e in out if e is not None])
        if not shared:
            return ellipses, None
        pairs = np.repeat(ellipses.as_params()[:, None], len(ids), 1)  # (D, M, 5)
        for k, i in enumerate(to_predict):
            pairs[i] = rows[k]
        return ellipses, Ellipse.from_params(pairs)

    @staticmethod
    def _has_head(scene: SceneMap, models: SceneModels, label: str) -> bool:
        """Whether the predictor can predict for a label (unknown labels are never matched)."""
        if label not in scene.category_id_to_label.values():
            return False
        return models.predictor is None or any(
            scene.label(o.category_id) == label and o.object_id in models.predictor.heads
            for o in scene.objects)

    @staticmethod
    def _predict(scene: SceneMap, models: SceneModels, detections: list[Detection],
                 rgb: np.ndarray | None) -> Ellipse:
        """Every head's ellipse (B, H) for box detections (one network call)."""
        if models.predictor is None:
            raise LocalizeError("no_predictor", f"scene {scene.name!r} has no ellipse "
                                "predictor: send ellipses, or boxes with ellipse_mode "
                                "'inscribed'", "unsupported")
        if rgb is None:
            raise LocalizeError("image_required", "the ellipse predictor needs the image: "
                                "send it with the boxes, or send ellipses, or ellipse_mode "
                                "'inscribed'")
        boxes = np.array([d.box for d in detections], float)
        return models.predictor.predict_heads(rgb, boxes)

    def _pose(self, scene: SceneMap, query: LocalizeQuery, detections: tuple[Detection, ...],
              ellipses: Ellipse, per_object: Ellipse | None) -> PoseReport:
        problem = _problem(scene, query.camera, detections, ellipses, per_object)
        prior = query.orientation
        if prior is not None and query.camera_axes is CameraAxes.OPENGL:
            prior = prior @ CV_FROM_GL
        options = self.options
        if prior is not None and query.orientation_sigma_deg > 0:
            options = replace(options, orientation_prior_sigma_deg=query.orientation_sigma_deg)
        gravity = query.gravity
        if gravity is not None and query.camera_axes is CameraAxes.OPENGL:
            gravity = CV_FROM_GL.T @ gravity  # the same vector in OpenCV axes
        return estimate_pose(problem, options, prior, gravity, query.location)

    def _result(self, scene: SceneMap, query: LocalizeQuery, detections: tuple[Detection, ...],
                ellipses: Ellipse, report: PoseReport, timings: dict[str, float]
                ) -> LocalizeResult:
        world_from_cam = report.cam_from_world.inverse() if report.success else None
        if world_from_cam is not None and query.camera_axes is CameraAxes.OPENGL:
            world_from_cam = Rigid3(world_from_cam.R @ CV_FROM_GL, world_from_cam.t)
        out = _localized(scene, detections, ellipses, report.matches, report.inlier_mask)
        return LocalizeResult(scene.name, report, world_from_cam, out, timings,
                              _label_warnings(scene, detections))


def _localized(scene: SceneMap, detections: tuple[Detection, ...], ellipses: Ellipse,
               matches: IntArray, inliers: np.ndarray) -> tuple[LocalizedEllipse, ...]:
    """The answer's detections: each with the ellipse used (D,), its match (D,) and flag (D,)."""
    ids = scene.object_ids
    out = []
    for i, det in enumerate(detections):
        e = ellipses[i]
        box = det.box if det.box is not None else tuple(float(v) for v in e.box())
        match = int(matches[i])
        out.append(LocalizedEllipse(det.label, det.score, (box[0], box[1], box[2], box[3]), e,
                                    int(ids[match]) if match >= 0 else None, bool(inliers[i])))
    return tuple(out)


def _problem(scene: SceneMap, camera: CameraIntrinsics, detections: tuple[Detection, ...],
             ellipses: Ellipse, per_object: Ellipse | None) -> PoseProblem:
    """A frame's correspondence problem: its ideal-pinhole ellipses (D,) and labels vs the map.

    Labels the scene does not know, and outlines the lens model cannot undistort, match
    nothing (label -1).
    """
    label_to_category = {label: cid for cid, label in scene.category_id_to_label.items()}
    labels = np.array([label_to_category.get(d.label, -1) for d in detections],
                      dtype=np.int64)
    ideal, usable = _undistorted(camera, ellipses)
    labels[~usable] = -1  # an outline the lens model cannot undistort matches nothing
    ideal_pairs = None
    if per_object is not None:
        D, M = per_object.shape
        flat = per_object[np.arange(D * M) // M, np.arange(D * M) % M]
        pairs, pair_usable = _undistorted(camera, flat)
        labels[~pair_usable.reshape(D, M).all(axis=1)] = -1
        ideal_pairs = Ellipse.from_params(pairs.as_params().reshape(D, M, 5))
    return PoseProblem(ideal, labels, scene.ellipsoids, scene.category_ids, camera.K,
                       scene.up, pair_ellipses=ideal_pairs,
                       image_size=(camera.width, camera.height), floor=scene.floor,
                       ceiling=scene.ceiling)


def _label_warnings(scene: SceneMap, detections: tuple[Detection, ...]) -> tuple[str, ...]:
    """One sentence per label of the detections that the scene does not know."""
    known = set(scene.category_id_to_label.values())
    unknown = sorted({d.label for d in detections} - known)
    if not unknown:
        return ()
    return tuple(f"label {label!r} is not one of scene {scene.name!r} (its labels: "
                 f"{', '.join(sorted(known))}): those detections were matched to nothing"
                 for label in unknown[:10])


def predictable(box: tuple[float, float, float, float], camera: CameraIntrinsics) -> bool:
    """Whether the predictor can see a box.

    It must overlap the image by a pixel or more in both directions and be at most four
    times the image's size; otherwise the crop holds nothing of the object and the network's
    output means nothing.
    """
    x1, y1, x2, y2 = box
    overlap_x = min(x2, camera.width) - max(x1, 0.0)
    overlap_y = min(y2, camera.height) - max(y1, 0.0)
    return (overlap_x >= 1 and overlap_y >= 1 and x2 - x1 <= 4 * camera.width
            and y2 - y1 <= 4 * camera.height)


def _inscribed_where_invalid(heads: Ellipse, detections: list[Detection]) -> Ellipse:
    """Heads (B, M) with every non-finite or degenerate prediction replaced.

    The replacement is the ellipse inscribed in the box (the baseline), so that no NaN
    reaches the pose or the answer.
    """
    params = heads.as_params()
    ok = np.isfinite(params).all(axis=-1) & (params[..., 2:4] > 0).all(axis=-1)
    bad = np.logical_not(np.asarray(ok, bool))
    if not bad.any():
        return heads
    for i in np.flatnonzero(bad.any(axis=1)):
        box = detections[i].box
        assert box is not None  # only boxes are predicted
        params[i, bad[i]] = Ellipse.inscribed_in_box(np.array(box)).as_params()
    return Ellipse.from_params(params)


def _undistorted(camera: CameraIntrinsics, ellipses: Ellipse) -> tuple[Ellipse, np.ndarray]:
    """Ideal-pinhole ellipses (N,) and which ones could be undistorted (N,) bool.

    An outline reaching far outside the frame, where the lens model is not invertible, has
    no ideal ellipse; it keeps its observed one and is marked unusable.
    """
    usable = np.ones(len(ellipses), bool)
    if not camera.has_distortion or len(ellipses) == 0:
        return ellipses, usable
    params = ellipses.as_params().copy()
    for i in range(len(ellipses)):
        try:
            fixed = camera.undistort_ellipse(ellipses[i]).as_params()
        except (ValueError, np.linalg.LinAlgError):
            usable[i] = False
            continue
        if np.isfinite(fixed).all():
            params[i] = fixed
        else:
            usable[i] = False
    return Ellipse.from_params(params), usable
