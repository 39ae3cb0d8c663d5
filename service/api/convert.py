"""Between REST schemas and pipeline types (the only place both appear)."""

from __future__ import annotations

import math

import numpy as np

from service.api.schemas import (
    CameraIn,
    Conventions,
    DetectionIn,
    EllipseIO,
    EllipseOut,
    LocalizeFields,
    LocalizeResponse,
    LocalizeSessionFields,
    LocalizeSessionResponse,
    LocationPriorIn,
    PoseOut,
    Quality,
    QuaternionIO,
    SessionFrameOut,
    SessionQuality,
    TransformOut,
)
from service.geometry.camera import CameraIntrinsics
from service.geometry.ellipse import Ellipse
from service.geometry.rigid import Quaternion, Rigid3
from service.pipeline.localizer import (
    CameraAxes,
    Detection,
    EllipseMode,
    LocalizedEllipse,
    LocalizeQuery,
    LocalizeResult,
    SessionFrameQuery,
    SessionQuery,
    SessionResult,
)
from service.pose.types import LocationPrior

#: A prior's spread under this is exact: its weight (``1/σ²``) would overflow the refinement.
MIN_SIGMA_DEG = 0.01


def _camera(c: CameraIn) -> CameraIntrinsics:
    """The pipeline's intrinsics of a request camera."""
    return CameraIntrinsics(c.width, c.height, c.fx, c.fy, c.cx, c.cy,
                            tuple(c.distortion or ()))


def _detections(dets: list[DetectionIn] | None) -> tuple[Detection, ...] | None:
    """A request's detections (None: the detector must run)."""
    if dets is None:
        return None
    return tuple(Detection(d.label, d.box, None if d.ellipse is None else
                           Ellipse(d.ellipse.center, d.ellipse.axes, d.ellipse.angle), d.score)
                 for d in dets)


def _rotation(q: QuaternionIO) -> np.ndarray:
    """The (3, 3) rotation of a unit quaternion."""
    return Quaternion.from_dict({"x": q.x, "y": q.y, "z": q.z, "w": q.w}).as_matrix()


def _location(prior: LocationPriorIn | None) -> LocationPrior | None:
    """The pipeline's location prior (map frame), if any."""
    return None if prior is None else LocationPrior(np.array(prior.position, dtype=float),
                                                    prior.radius_m)


def to_query(req: LocalizeFields, image: np.ndarray | None) -> LocalizeQuery:
    """A pipeline query from a validated request (and its decoded image, if any)."""
    prior = None if req.orientation is None else _rotation(req.orientation)
    gravity = None if req.gravity is None else np.array(req.gravity, dtype=float)
    sigma = req.orientation_sigma_deg if req.orientation_sigma_deg >= MIN_SIGMA_DEG else 0.0
    return LocalizeQuery(_camera(req.camera), _detections(req.detections), req.scene, prior,
                         CameraAxes(req.camera_axes), EllipseMode(req.ellipse_mode), image,
                         sigma, gravity, _location(req.location_prior))


def to_session_query(req: LocalizeSessionFields, images: list[np.ndarray | None]
                     ) -> SessionQuery:
    """A pipeline session from a validated request and each frame's decoded image (or None)."""
    frames = tuple(
        SessionFrameQuery(_camera(f.camera),
                          Rigid3(_rotation(f.session_from_camera.orientation),
                                 np.array(f.session_from_camera.position, dtype=float)),
                          _detections(f.detections), image)
        for f, image in zip(req.frames, images, strict=True))
    up = None if req.session_up is None else np.array(req.session_up, dtype=float)
    return SessionQuery(frames, req.scene, CameraAxes(req.camera_axes), up,
                        EllipseMode(req.ellipse_mode), _location(req.location_prior),
                        req.max_position_std_m, req.max_orientation_std_deg)


def _pose_out(w: Rigid3) -> PoseOut:
    """The answer's pose of ``world_from_cam``."""
    q = Quaternion.from_matrix(w.R)
    return PoseOut(position=tuple(float(v) for v in w.t), orientation=QuaternionIO(**q.as_dict()),
                   world_from_cam=w.matrix().tolist(),
                   cam_from_world=w.inverse().matrix().tolist())


def _ellipses_out(found: tuple[LocalizedEllipse, ...]) -> list[EllipseOut]:
    """The answer's detections."""
    return [EllipseOut(label=e.label, score=e.score, box=e.box,
                       ellipse=EllipseIO(center=(float(e.ellipse.center[0]),
                                                 float(e.ellipse.center[1])),
                                         axes=(float(e.ellipse.axes[0]),
                                               float(e.ellipse.axes[1])),
                                         angle=float(e.ellipse.angle)),
                       object_id=e.object_id, inlier=e.inlier) for e in found]


def _nfa(value: float) -> float | None:
    """``log10_nfa`` rounded, or None when no pose was tested (NaN)."""
    return None if math.isnan(value) else round(value, 3)


def to_response(result: LocalizeResult, req: LocalizeFields) -> LocalizeResponse:
    """The response body of a pipeline result."""
    report = result.report
    spread = report.covariance if result.localized else None
    pose = None if result.world_from_cam is None else _pose_out(result.world_from_cam)
    ellipses = _ellipses_out(result.ellipses)
    return LocalizeResponse(
        warnings=list(result.warnings),
        status="localized" if result.localized else "not_localized",
        failure_reason=None if report.failure_reason is None else str(report.failure_reason),
        pose=pose, ellipses=ellipses,
        quality=Quality(num_detections=len(result.ellipses), num_inliers=report.num_inliers,
                        solver=None if report.solver is None else str(report.solver),
                        mean_iou=report.mean_iou,
                        log10_nfa=_nfa(report.log10_nfa),
                        position_std_m=None if spread is None else spread.position_std_m,
                        orientation_std_deg=None if spread is None
                        else spread.orientation_std_deg),
        timings_ms={k: round(v, 3) for k, v in result.timings_ms.items()},
        scene=result.scene, request_id=req.request_id,
        capture_timestamp=req.capture_timestamp,
        conventions=Conventions(camera_axes=req.camera_axes))


def to_session_response(result: SessionResult, req: LocalizeSessionFields
                        ) -> LocalizeSessionResponse:
    """The response body of a session's result."""
    report = result.report
    transform = None
    if result.map_from_session is not None:
        m = result.map_from_session
        transform = TransformOut(position=tuple(float(v) for v in m.t),
                                 orientation=QuaternionIO(**Quaternion.from_matrix(m.R).as_dict()),
                                 matrix=m.matrix().tolist())
    frames = [SessionFrameOut(ellipses=_ellipses_out(found),
                              num_inliers=sum(e.inlier for e in found),
                              capture_timestamp=f.capture_timestamp)
              for found, f in zip(result.frames, req.frames, strict=True)]
    objects = {e.object_id for found in result.frames for e in found if e.inlier}
    return LocalizeSessionResponse(
        status="localized" if result.localized else "not_localized",
        failure_reason=None if report.failure_reason is None else str(report.failure_reason),
        map_from_session=transform,
        pose=None if result.world_from_cam is None else _pose_out(result.world_from_cam),
        frames=frames,
        quality=SessionQuality(num_frames=len(frames),
                               num_detections=sum(len(f) for f in result.frames),
                               num_inliers=report.num_inliers, num_objects=len(objects),
                               solver=report.solver, mean_iou=report.mean_iou,
                               log10_nfa=_nfa(report.log10_nfa),
                               position_std_m=report.position_std_m,
                               orientation_std_deg=report.orientation_std_deg),
        timings_ms={k: round(v, 3) for k, v in result.timings_ms.items()},
        scene=result.scene, request_id=req.request_id,
        conventions=Conventions(camera_axes=req.camera_axes), warnings=list(result.warnings))
