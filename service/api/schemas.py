"""Request and response bodies of the REST API (``docs/conventions.md``), with examples.

Pydantic types live here and in the routes only; :mod:`service.api.convert` turns them
into pipeline types and back.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from service.geometry.camera import CameraIntrinsics
from service.pose.session import MAX_FRAMES, MAX_ORIENTATION_STD_DEG, MAX_POSITION_STD_M

#: Pixel quantities are bounded (far beyond any camera) so that derived sizes stay finite.
PX = 1e6
Pixel = Annotated[float, Field(ge=-PX, le=PX)]
SemiAxis = Annotated[float, Field(ge=0.5, le=PX)]
UnitComponent = Annotated[float, Field(ge=-1, le=1)]
Vec2 = tuple[Pixel, Pixel]
Vec3 = tuple[float, float, float]
Bounded = Annotated[float, Field(ge=-PX, le=PX)]
Box = tuple[Pixel, Pixel, Pixel, Pixel]
#: Standard base64 with padding (what ``base64.b64decode(validate=True)`` accepts).
BASE64 = r"^(?:[A-Za-z0-9+/]{4})*(?:[A-Za-z0-9+/]{2}==|[A-Za-z0-9+/]{3}=)?$"



#: The longest scene name a request may carry (REST body and path, gRPC alike).
SCENE_NAME_MAX = 200

class Strict(BaseModel):
    """Unknown fields are errors: a misspelt field must not be silently ignored."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class Answer(BaseModel):
    """A part of an answer: a non-finite number in it is a bug, refused when it is built."""

    model_config = ConfigDict(allow_inf_nan=False)


class CameraIn(Strict):
    """Pinhole intrinsics of the frame (px), optional OpenCV distortion."""

    width: int = Field(gt=0, le=100_000, examples=[640])
    height: int = Field(gt=0, le=100_000, examples=[480])
    fx: float = Field(gt=0, le=PX, examples=[600.0])
    fy: float = Field(gt=0, le=PX, examples=[600.0])
    cx: Pixel = Field(examples=[319.5])
    cy: Pixel = Field(examples=[239.5])
    distortion: list[Annotated[float, Field(ge=-1000, le=1000)]] | None = Field(
        None, min_length=4, max_length=5,
        description="OpenCV k1, k2, p1, p2[, k3]; must be invertible over the image",
        examples=[[0.01, -0.02, 0.0, 0.0]])

    @model_validator(mode="after")
    def _invertible(self) -> CameraIn:
        if self.distortion:
            camera = CameraIntrinsics(self.width, self.height, self.fx, self.fy, self.cx,
                                      self.cy, tuple(self.distortion))
            problem = camera.distortion_problem()
            if problem is not None:
                raise ValueError(problem)
        return self


class QuaternionIO(Strict):
    """A unit quaternion with named fields, scalar last."""

    x: UnitComponent
    y: UnitComponent
    z: UnitComponent
    w: UnitComponent

    @model_validator(mode="after")
    def _unit(self) -> QuaternionIO:
        norm = math.sqrt(self.x**2 + self.y**2 + self.z**2 + self.w**2)
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"quaternion must have unit norm (got {norm:.6g})")
        return self


class EllipseIn(Strict):
    """An ellipse: centre px, semi-axes px, angle of the first axis from +x towards +y (rad)."""

    center: Vec2 = Field(examples=[[320.0, 240.0]])
    axes: tuple[SemiAxis, SemiAxis] = Field(description="semi-axes (px), both >= 0.5",
                                            examples=[[40.0, 25.0]])
    angle: float = Field(ge=-1000, le=1000, examples=[0.3])


class EllipseIO(Answer):
    """An ellipse of the answer: centre px, semi-axes px (a >= b), angle in [-pi/2, pi/2)."""

    center: tuple[float, float]
    axes: tuple[float, float]
    angle: float


class DetectionIn(Strict):
    """A detection from the client: a label with a box (xyxy px) and/or a ready ellipse."""

    label: str = Field(min_length=1, max_length=200, examples=["mug"])
    box: Box | None = Field(None, description="[x1, y1, x2, y2] px, at least 1 px wide and "
                            "high", examples=[[280.0, 215.0, 360.0, 265.0]])
    ellipse: EllipseIn | None = None
    score: float | None = Field(None, ge=0, le=1)

    @model_validator(mode="after")
    def _box_or_ellipse(self) -> DetectionIn:
        if self.box is None and self.ellipse is None:
            raise ValueError("a detection needs a box or an ellipse")
        if self.box is not None and (self.box[2] - self.box[0] < 1
                                     or self.box[3] - self.box[1] < 1):
            raise ValueError("box must be [x1, y1, x2, y2] with x2 >= x1 + 1 and "
                             "y2 >= y1 + 1 (px)")
        return self


class LocationPriorIn(Strict):
    """Where the camera is known to be (GPS, Wi-Fi, the last pose), in the map's frame."""

    position: tuple[Bounded, Bounded, Bounded] = Field(description="m, map frame")
    radius_m: float = Field(gt=0, le=PX, description="m")


class LocalizeFields(Strict):
    """A frame's camera and its detections: the ``request`` part of a multipart request."""

    scene: str | None = Field(None, max_length=SCENE_NAME_MAX, examples=["tabletop"],
                              description="may be omitted when exactly one scene is loaded")
    camera: CameraIn
    orientation: QuaternionIO | None = Field(
        None, description="world_from_cam rotation prior (e.g. from an IMU), in camera_axes")
    orientation_sigma_deg: float = Field(
        0.0, ge=0, le=90, description="spread of the orientation prior (deg): 0 (or under "
        "0.01) holds it exact (P1E); more lets the pose refine the rotation within about that "
        "spread")
    gravity: tuple[Bounded, Bounded, Bounded] | None = Field(
        None, description="direction of gravity (down) in the camera frame of camera_axes "
        "(what an accelerometer, ARKit or ARCore report), any norm > 0: fixes roll and pitch, "
        "so two objects are enough whatever the camera roll; ignored when `orientation` is "
        "given (it holds gravity already)", examples=[[0.0, 9.81, 0.0]])
    location_prior: LocationPriorIn | None = Field(
        None, description="the camera is within radius_m of position (map frame): only the "
        "objects a camera there could see are candidates, and poses outside are refused")
    camera_axes: Literal["opencv", "opengl"] = "opencv"
    detections: list[DetectionIn] | None = Field(
        None, description="boxes (then only the ellipse predictor runs) or ready ellipses "
        "(then only the pose runs); omitted: the scene's detector runs on the image")
    ellipse_mode: Literal["predicted", "inscribed"] = "predicted"
    request_id: str | None = Field(None, max_length=200)
    capture_timestamp: float | Annotated[str, Field(max_length=200)] | None = Field(
        None, description="echoed back as sent")

    @model_validator(mode="after")
    def _gravity_not_zero(self) -> LocalizeFields:
        if self.gravity is not None and not any(self.gravity):
            raise ValueError("gravity must not be the zero vector")
        return self


class LocalizeRequest(LocalizeFields):
    """``POST /v1/localize`` as JSON: the fields, and the image as base64 if there is one."""

    image: str | None = Field(
        None, description="base64 JPEG or PNG (JSON requests only); not base64: 400 "
        "`malformed_image`", json_schema_extra={"contentEncoding": "base64", "pattern": BASE64})


class LocalizeMultipart(BaseModel):
    """``POST /v1/localize`` as ``multipart/form-data`` (documentation only)."""

    model_config = ConfigDict(extra="forbid")

    request: LocalizeFields = Field(description="the request as a JSON part")
    image: bytes | None = Field(None, description="the frame: a JPEG or PNG file part",
                                json_schema_extra={"format": "binary"})


#: Frames an AR session request may hold (``docs/conventions.md``, AR sessions).
MAX_SESSION_FRAMES = MAX_FRAMES


class RigidIn(Strict):
    """A rigid pose: ``position`` (m) and a unit ``orientation`` quaternion."""

    position: tuple[Bounded, Bounded, Bounded] = Field(description="m",
                                                       examples=[[0.0, 1.4, 0.0]])
    orientation: QuaternionIO


class SessionFrameFields(Strict):
    """One frame of an AR session: its camera, the tracker's pose of it, its detections."""

    camera: CameraIn
    session_from_camera: RigidIn = Field(
        description="the tracker's camera pose in its session frame (ARKit/ARCore "
        "`camera.transform`), the camera in camera_axes: x_session = R x_cam + t")
    detections: list[DetectionIn] | None = Field(
        None, description="as for one frame; omitted: the scene's detector runs on the "
        "frame's image")
    capture_timestamp: float | Annotated[str, Field(max_length=200)] | None = Field(
        None, description="echoed back as sent")


class SessionFrameRequest(SessionFrameFields):
    """A JSON session frame: the fields, and its image as base64 if there is one."""

    image: str | None = Field(
        None, description="base64 JPEG or PNG (JSON requests only)",
        json_schema_extra={"contentEncoding": "base64", "pattern": BASE64})


class LocalizeSessionFields(Strict):
    """An AR session: frames tracked in one session frame (the ``request`` part of multipart)."""

    scene: str | None = Field(None, max_length=SCENE_NAME_MAX, examples=["tabletop"],
                              description="may be omitted when exactly one scene is loaded")
    camera_axes: Literal["opencv", "opengl"] = Field(
        "opencv", description="axes of every camera pose in and out (ARKit/ARCore: opengl)")
    session_up: tuple[Bounded, Bounded, Bounded] | None = Field(
        None, description="the session frame's up, any norm > 0 (ARKit/ARCore: [0, 1, 0]): "
        "the alignment keeps it (yaw and translation); omitted: 6 degrees of freedom",
        examples=[[0.0, 1.0, 0.0]])
    ellipse_mode: Literal["predicted", "inscribed"] = "predicted"
    location_prior: LocationPriorIn | None = Field(
        None, description="the last camera is within radius_m of position (map frame): an "
        "alignment that puts it elsewhere is refused (prior_inconsistent)")
    max_position_std_m: float = Field(
        MAX_POSITION_STD_M, gt=0, le=1e6, description="refuse (insufficient_evidence) an "
        "answer whose quality.position_std_m (the last camera's 1-sigma radius, m) is larger")
    max_orientation_std_deg: float = Field(
        MAX_ORIENTATION_STD_DEG, gt=0, le=360, description="the same for "
        "quality.orientation_std_deg (the last camera's rotation, deg)")
    request_id: str | None = Field(None, max_length=200)
    frames: list[SessionFrameFields] = Field(
        min_length=1, description=f"1 to {MAX_SESSION_FRAMES} frames, oldest first "
        f"(more: 413 too_many_frames); the last one's pose is answered")

    @model_validator(mode="after")
    def _up_not_zero(self) -> LocalizeSessionFields:
        if self.session_up is not None and not any(self.session_up):
            raise ValueError("session_up must not be the zero vector")
        return self


class LocalizeSessionRequest(LocalizeSessionFields):
    """``POST /v1/localize/session`` as JSON: each frame's image as base64, if any."""

    frames: list[SessionFrameRequest] = Field(  # type: ignore[assignment]
        min_length=1, description=f"1 to {MAX_SESSION_FRAMES} frames, oldest first "
        f"(more: 413 too_many_frames); the last one's pose is answered")


class LocalizeSessionMultipart(BaseModel):
    """``POST /v1/localize/session`` as ``multipart/form-data`` (documentation only)."""

    model_config = ConfigDict(extra="forbid")

    request: LocalizeSessionFields = Field(description="the session as a JSON part")
    image_0: bytes | None = Field(None, description="frame 0's image (a JPEG or PNG file "
                                  "part); image_1, ... the next frames'",
                                  json_schema_extra={"format": "binary"})


class PoseOut(Answer):
    """The camera pose in the scene's world frame."""

    position: Vec3 = Field(description="camera centre in the world (m)")
    orientation: QuaternionIO = Field(description="world_from_cam rotation")
    world_from_cam: list[list[float]] = Field(description="4x4, row-major")
    cam_from_world: list[list[float]] = Field(description="4x4, row-major")


class EllipseOut(Answer):
    """A detection of the answer: the ellipse used, its match and whether it is an inlier."""

    label: str
    score: float | None
    box: tuple[float, float, float, float]
    ellipse: EllipseIO
    object_id: int | None
    inlier: bool


class Quality(Answer):
    """How well the pose is supported."""

    num_detections: int
    num_inliers: int
    solver: str | None
    mean_iou: float
    log10_nfa: float | None = Field(
        None, description="log10 of the number of false alarms: how many poses this well "
        "supported chance would give per frame (a pose is answered only below -2); null when "
        "no pose was tested")
    position_std_m: float | None = Field(
        None, ge=0, description="1-sigma radius of the camera position (m): sqrt of the "
        "trace of its first-order covariance, from the refinement's Jacobian and the ellipse "
        "noise its residuals show; null when not localized")
    orientation_std_deg: float | None = Field(
        None, ge=0, description="the same for the rotation vector (deg); 0 when the "
        "orientation prior was held exact")


class Conventions(BaseModel):
    """The conventions the response is expressed in."""

    camera_axes: str
    quaternion: str = "xyzw (scalar last)"
    units: str = "m"
    pixels: str = "x right, y down, top-left pixel centre at (0, 0)"


class LocalizeResponse(Answer):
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
    warnings: list[str] = Field(default_factory=list, description="what the client may want "
                                "to fix, e.g. a detection label the scene does not know")


class TransformOut(Answer):
    """A rigid transform: ``x_out = R x_in + t``."""

    position: Vec3 = Field(description="t (m)")
    orientation: QuaternionIO = Field(description="R")
    matrix: list[list[float]] = Field(description="4x4, row-major")


class SessionFrameOut(Answer):
    """One frame of a session's answer: its detections, matched under the alignment."""

    ellipses: list[EllipseOut]
    num_inliers: int
    capture_timestamp: float | str | None = None


class SessionQuality(Answer):
    """How well the alignment is supported, over all the frames."""

    num_frames: int
    num_detections: int
    num_inliers: int
    num_objects: int = Field(description="distinct map objects among the inliers")
    solver: str | None = Field(None, description="session_up (4 degrees of freedom) or "
                               "frame_lifted (6)")
    mean_iou: float
    log10_nfa: float | None = Field(None, description="the significance of all frames' "
                                    "evidence together (answered only below -2)")
    position_std_m: float | None = Field(None, ge=0, description="1-sigma radius of the "
                                         "last camera's centre in the map (m)")
    orientation_std_deg: float | None = Field(None, ge=0, description="the same for the "
                                              "alignment's rotation (deg)")


class LocalizeSessionResponse(Answer):
    """The session's answer; HTTP 200 whether or not it aligned."""

    status: Literal["localized", "not_localized"]
    failure_reason: str | None = None
    map_from_session: TransformOut | None = Field(
        None, description="x_map = R x_session + t: place session content in the map")
    pose: PoseOut | None = Field(None, description="the last frame's camera in the map")
    frames: list[SessionFrameOut]
    quality: SessionQuality
    timings_ms: dict[str, float]
    scene: str
    request_id: str | None = None
    conventions: Conventions
    warnings: list[str] = Field(default_factory=list)


class SceneSummary(BaseModel):
    """``GET /v1/scenes`` entry."""

    name: str
    num_objects: int
    labels: list[str]
    has_detector: bool
    has_predictor: bool


class SceneEllipsoid(BaseModel):
    """An object's ellipsoid: centre (m), semi-axes (m), R whose columns are its axes."""

    center: Vec3
    axes: Vec3
    R: list[list[float]] = Field(description="3x3, row-major")


class SceneObject(BaseModel):
    """One object of a scene map."""

    object_id: int
    category_id: int
    ellipsoid: SceneEllipsoid


class SceneDocument(BaseModel):
    """``GET /v1/scenes/{name}``: the scene-map document (without server paths)."""

    format_version: int
    name: str
    units: str
    up: tuple[float, float, float]
    floor: float | None = Field(None, description="height along up of the floor plane (m): "
                                "no camera is below it")
    ceiling: float | None = Field(None, description="height along up that no camera is "
                                  "above (m)")
    category_id_to_label: dict[str, str]
    objects: list[SceneObject]


class Live(BaseModel):
    """``GET /health/live``."""

    status: Literal["ok"]


class Ready(BaseModel):
    """``GET /health/ready`` when ready.

    ``scenes`` names the loaded scenes only where a caller may list them anyway: always on an
    open service, and for a valid key (its scenes) when keys are on; ``scene_count`` is for
    everyone (a probe needs no names).
    """

    status: Literal["ready"]
    scene_count: int
    scenes: list[str]


class Problem(BaseModel):
    """RFC 9457 problem details, with a stable ``code``."""

    type: str = "about:blank"
    title: str
    status: int
    detail: str
    code: str
    errors: list[dict[str, Any]] | None = Field(
        None, description="the failing fields (at most 20; error_count has the total)")
    error_count: int | None = None


#: Every field name a request may carry (for "did you mean" on an unknown one).
FIELD_NAMES = sorted({name for model in (LocalizeRequest, DetectionIn, CameraIn, EllipseIO,
                                         QuaternionIO, LocationPriorIn,
                                         LocalizeSessionRequest, SessionFrameRequest, RigidIn)
                      for name in model.model_fields})
