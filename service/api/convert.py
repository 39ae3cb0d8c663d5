"""Between REST schemas and pipeline types (the only place both appear)."""

from __future__ import annotations

import math

import numpy as np

from service.api.schemas import (
    Conventions,
    EllipseIO,
    EllipseOut,
    LocalizeFields,
    LocalizeResponse,
    PoseOut,
    Quality,
    QuaternionIO,
)
from service.geometry.camera import CameraIntrinsics
from service.geometry.ellipse import Ellipse
from service.geometry.rigid import Quaternion
from service.pipeline.localizer import (
    CameraAxes,
    Detection,
    EllipseMode,
    LocalizeQuery,
    LocalizeResult,
)
from service.pose.types import LocationPrior

#: A prior's spread under this is exact: its weight (``1/σ²``) would overflow the refinement.
MIN_SIGMA_DEG = 0.01


def to_query(req: LocalizeFields, image: np.ndarray | None) -> LocalizeQuery:
    """A pipeline query from a validated request (and its decoded image, if any)."""
    c = req.camera
    camera = CameraIntrinsics(c.width, c.height, c.fx, c.fy, c.cx, c.cy,
                              tuple(c.distortion or ()))
    detections = None
    if req.detections is not None:
        detections = tuple(
            Detection(d.label, d.box,
                      None if d.ellipse is None else Ellipse(d.ellipse.center, d.ellipse.axes,
                                                             d.ellipse.angle), d.score)
            for d in req.detections)
    prior = None
    if req.orientation is not None:
        q = req.orientation
        prior = Quaternion.from_dict({"x": q.x, "y": q.y, "z": q.z, "w": q.w}).as_matrix()
    gravity = None if req.gravity is None else np.array(req.gravity, dtype=float)
    location = None if req.location_prior is None else LocationPrior(
        np.array(req.location_prior.position, dtype=float), req.location_prior.radius_m)
    sigma = req.orientation_sigma_deg if req.orientation_sigma_deg >= MIN_SIGMA_DEG else 0.0
    return LocalizeQuery(camera, detections, req.scene, prior, CameraAxes(req.camera_axes),
                         EllipseMode(req.ellipse_mode), image, sigma, gravity, location)


def to_response(result: LocalizeResult, req: LocalizeFields) -> LocalizeResponse:
    """The response body of a pipeline result."""
    report = result.report
    spread = report.covariance if result.localized else None
    pose = None
    if result.world_from_cam is not None:
        w = result.world_from_cam
        q = Quaternion.from_matrix(w.R)
        pose = PoseOut(position=tuple(float(v) for v in w.t),
                       orientation=QuaternionIO(**q.as_dict()),
                       world_from_cam=w.matrix().tolist(),
                       cam_from_world=w.inverse().matrix().tolist())
    ellipses = [EllipseOut(label=e.label, score=e.score, box=e.box,
                           ellipse=EllipseIO(center=(float(e.ellipse.center[0]),
                                                     float(e.ellipse.center[1])),
                                             axes=(float(e.ellipse.axes[0]),
                                                   float(e.ellipse.axes[1])),
                                             angle=float(e.ellipse.angle)),
                           object_id=e.object_id, inlier=e.inlier) for e in result.ellipses]
    return LocalizeResponse(
        warnings=list(result.warnings),
        status="localized" if result.localized else "not_localized",
        failure_reason=None if report.failure_reason is None else str(report.failure_reason),
        pose=pose, ellipses=ellipses,
        quality=Quality(num_detections=len(result.ellipses), num_inliers=report.num_inliers,
                        solver=None if report.solver is None else str(report.solver),
                        mean_iou=report.mean_iou,
                        log10_nfa=None if math.isnan(report.log10_nfa)
                        else round(report.log10_nfa, 3),
                        position_std_m=None if spread is None else spread.position_std_m,
                        orientation_std_deg=None if spread is None
                        else spread.orientation_std_deg),
        timings_ms={k: round(v, 3) for k, v in result.timings_ms.items()},
        scene=result.scene, request_id=req.request_id,
        capture_timestamp=req.capture_timestamp,
        conventions=Conventions(camera_axes=req.camera_axes))
