"""Request and response bodies of the REST API (``conventions.md``), with examples.

Pydantic types live here and in the routes only; :mod:`service.api.rest.convert` turns them
into pipeline types and back.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
Box = tuple[float, float, float, float]


class Strict(BaseModel):
    """Unknown fields are errors: a misspelt field must not be silently ignored."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class CameraIn(Strict):
    """Pinhole intrinsics of the frame (px), optional OpenCV distortion."""

    width: int = Field(gt=0, examples=[640])
    height: int = Field(gt=0, examples=[480])
    fx: float = Field(gt=0, examples=[600.0])
    fy: float = Field(gt=0, examples=[600.0])
    cx: float = Field(examples=[319.5])
    cy: float = Field(examples=[239.5])
    distortion: list[float] | None = Field(
        None, description="OpenCV k1, k2, p1, p2[, k3]", examples=[[0.01, -0.02, 0.0, 0.0]])

    @field_validator("distortion")
    @classmethod
    def _four_or_five(cls, v: list[float] | None) -> list[float] | None:
        if v is not None and len(v) not in (4, 5):
            raise ValueError("distortion must have 4 or 5 coefficients (k1, k2, p1, p2[, k3])")
        return v


class QuaternionIO(Strict):
    """A unit quaternion with named fields, scalar last."""

    x: float
    y: float
    z: float
    w: float

    @model_validator(mode="after")
    def _unit(self) -> QuaternionIO:
        norm = math.sqrt(self.x**2 + self.y**2 + self.z**2 + self.w**2)
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"quaternion must have unit norm (got {norm:.6g})")
        return self


class EllipseIO(Strict):
    """An ellipse: centre px, semi-axes px, angle of the first axis from +x towards +y (rad)."""

    center: Vec2 = Field(examples=[[320.0, 240.0]])
    axes: Vec2 = Field(examples=[[40.0, 25.0]])
    angle: float = Field(examples=[0.3])

    @field_validator("axes")
    @classmethod
    def _positive(cls, v: Vec2) -> Vec2:
        if min(v) <= 0:
            raise ValueError("semi-axes must be > 0")
        return v


class DetectionIn(Strict):
    """A detection from the client: a label with a box (xyxy px) and/or a ready ellipse."""

    label: str = Field(min_length=1, examples=["mug"])
    box: Box | None = Field(None, examples=[[280.0, 215.0, 360.0, 265.0]])
    ellipse: EllipseIO | None = None
    score: float | None = Field(None, ge=0, le=1)

    @model_validator(mode="after")
    def _box_or_ellipse(self) -> DetectionIn:
        if self.box is None and self.ellipse is None:
            raise ValueError("a detection needs a box or an ellipse")
        if self.box is not None and (self.box[2] <= self.box[0] or self.box[3] <= self.box[1]):
            raise ValueError("box must be [x1, y1, x2, y2] with x2 > x1 and y2 > y1")
        return self


class LocalizeRequest(Strict):
    """``POST /v1/localize``: a frame's camera and its detections (or image)."""

    scene: str | None = Field(None, examples=["tabletop"])
    camera: CameraIn
    orientation: QuaternionIO | None = Field(
        None, description="world_from_cam rotation prior (e.g. from an IMU), in camera_axes")
    camera_axes: Literal["opencv", "opengl"] = "opencv"
    detections: list[DetectionIn] | None = None
    ellipse_mode: Literal["predicted", "inscribed"] = "predicted"
    image: str | None = Field(None, description="base64 JPEG or PNG (JSON requests only)")
    request_id: str | None = Field(None, max_length=200)
    capture_timestamp: float | str | None = None


class PoseOut(BaseModel):
    """The camera pose in the scene's world frame."""

    position: Vec3 = Field(description="camera centre in the world (m)")
    orientation: QuaternionIO = Field(description="world_from_cam rotation")
    world_from_cam: list[list[float]] = Field(description="4x4, row-major")
    cam_from_world: list[list[float]] = Field(description="4x4, row-major")


class EllipseOut(BaseModel):
    """A detection of the answer: the ellipse used, its match and whether it is an inlier."""

    label: str
    score: float | None
    box: Box
    ellipse: EllipseIO
    object_id: int | None
    inlier: bool


class Quality(BaseModel):
    """How well the pose is supported."""

    num_detections: int
    num_inliers: int
    solver: str | None
    mean_iou: float


class Conventions(BaseModel):
    """The conventions the response is expressed in."""

    camera_axes: str
    quaternion: str = "xyzw (scalar last)"
    units: str = "m"
    pixels: str = "x right, y down, top-left pixel centre at (0, 0)"


class LocalizeResponse(BaseModel):
    """The answer; HTTP 200 whether or not the frame was localized."""

    status: Literal["localized", "not_localized"]
    failure_reason: str | None = None
    pose: PoseOut | None = None
    ellipses: list[EllipseOut]
    quality: Quality
    timings_ms: dict[str, float]
    scene: str
    request_id: str | None = None
    capture_timestamp: float | str | None = None
    conventions: Conventions


class SceneSummary(BaseModel):
    """``GET /v1/scenes`` entry."""

    name: str
    num_objects: int
    labels: list[str]
    has_detector: bool
    has_predictor: bool


class Problem(BaseModel):
    """RFC 9457 problem details, with a stable ``code``."""

    type: str = "about:blank"
    title: str
    status: int
    detail: str
    code: str
    errors: list[dict[str, object]] | None = None
