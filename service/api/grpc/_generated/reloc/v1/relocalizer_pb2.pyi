from google.protobuf import struct_pb2 as _struct_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Camera(_message.Message):
    __slots__ = ("width", "height", "fx", "fy", "cx", "cy", "distortion")
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    FX_FIELD_NUMBER: _ClassVar[int]
    FY_FIELD_NUMBER: _ClassVar[int]
    CX_FIELD_NUMBER: _ClassVar[int]
    CY_FIELD_NUMBER: _ClassVar[int]
    DISTORTION_FIELD_NUMBER: _ClassVar[int]
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, width: _Optional[int] = ..., height: _Optional[int] = ..., fx: _Optional[float] = ..., fy: _Optional[float] = ..., cx: _Optional[float] = ..., cy: _Optional[float] = ..., distortion: _Optional[_Iterable[float]] = ...) -> None: ...

class Quaternion(_message.Message):
    __slots__ = ("x", "y", "z", "w")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    W_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    w: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ..., w: _Optional[float] = ...) -> None: ...

class Ellipse(_message.Message):
    __slots__ = ("center", "axes", "angle")
    CENTER_FIELD_NUMBER: _ClassVar[int]
    AXES_FIELD_NUMBER: _ClassVar[int]
    ANGLE_FIELD_NUMBER: _ClassVar[int]
    center: _containers.RepeatedScalarFieldContainer[float]
    axes: _containers.RepeatedScalarFieldContainer[float]
    angle: float
    def __init__(self, center: _Optional[_Iterable[float]] = ..., axes: _Optional[_Iterable[float]] = ..., angle: _Optional[float] = ...) -> None: ...

class Detection(_message.Message):
    __slots__ = ("label", "box", "ellipse", "score")
    LABEL_FIELD_NUMBER: _ClassVar[int]
    BOX_FIELD_NUMBER: _ClassVar[int]
    ELLIPSE_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    label: str
    box: _containers.RepeatedScalarFieldContainer[float]
    ellipse: Ellipse
    score: float
    def __init__(self, label: _Optional[str] = ..., box: _Optional[_Iterable[float]] = ..., ellipse: _Optional[_Union[Ellipse, _Mapping]] = ..., score: _Optional[float] = ...) -> None: ...

class LocalizeRequest(_message.Message):
    __slots__ = ("scene", "camera", "orientation", "camera_axes", "has_detections", "detections", "ellipse_mode", "image", "request_id", "capture_timestamp", "orientation_sigma_deg", "gravity", "location_prior")
    SCENE_FIELD_NUMBER: _ClassVar[int]
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    ORIENTATION_FIELD_NUMBER: _ClassVar[int]
    CAMERA_AXES_FIELD_NUMBER: _ClassVar[int]
    HAS_DETECTIONS_FIELD_NUMBER: _ClassVar[int]
    DETECTIONS_FIELD_NUMBER: _ClassVar[int]
    ELLIPSE_MODE_FIELD_NUMBER: _ClassVar[int]
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    CAPTURE_TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    ORIENTATION_SIGMA_DEG_FIELD_NUMBER: _ClassVar[int]
    GRAVITY_FIELD_NUMBER: _ClassVar[int]
    LOCATION_PRIOR_FIELD_NUMBER: _ClassVar[int]
    scene: str
    camera: Camera
    orientation: Quaternion
    camera_axes: str
    has_detections: bool
    detections: _containers.RepeatedCompositeFieldContainer[Detection]
    ellipse_mode: str
    image: bytes
    request_id: str
    capture_timestamp: _struct_pb2.Value
    orientation_sigma_deg: float
    gravity: _containers.RepeatedScalarFieldContainer[float]
    location_prior: LocationPrior
    def __init__(self, scene: _Optional[str] = ..., camera: _Optional[_Union[Camera, _Mapping]] = ..., orientation: _Optional[_Union[Quaternion, _Mapping]] = ..., camera_axes: _Optional[str] = ..., has_detections: _Optional[bool] = ..., detections: _Optional[_Iterable[_Union[Detection, _Mapping]]] = ..., ellipse_mode: _Optional[str] = ..., image: _Optional[bytes] = ..., request_id: _Optional[str] = ..., capture_timestamp: _Optional[_Union[_struct_pb2.Value, _Mapping]] = ..., orientation_sigma_deg: _Optional[float] = ..., gravity: _Optional[_Iterable[float]] = ..., location_prior: _Optional[_Union[LocationPrior, _Mapping]] = ...) -> None: ...

class LocationPrior(_message.Message):
    __slots__ = ("position", "radius_m")
    POSITION_FIELD_NUMBER: _ClassVar[int]
    RADIUS_M_FIELD_NUMBER: _ClassVar[int]
    position: _containers.RepeatedScalarFieldContainer[float]
    radius_m: float
    def __init__(self, position: _Optional[_Iterable[float]] = ..., radius_m: _Optional[float] = ...) -> None: ...

class Pose(_message.Message):
    __slots__ = ("position", "orientation", "world_from_cam", "cam_from_world")
    POSITION_FIELD_NUMBER: _ClassVar[int]
    ORIENTATION_FIELD_NUMBER: _ClassVar[int]
    WORLD_FROM_CAM_FIELD_NUMBER: _ClassVar[int]
    CAM_FROM_WORLD_FIELD_NUMBER: _ClassVar[int]
    position: _containers.RepeatedScalarFieldContainer[float]
    orientation: Quaternion
    world_from_cam: _containers.RepeatedScalarFieldContainer[float]
    cam_from_world: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, position: _Optional[_Iterable[float]] = ..., orientation: _Optional[_Union[Quaternion, _Mapping]] = ..., world_from_cam: _Optional[_Iterable[float]] = ..., cam_from_world: _Optional[_Iterable[float]] = ...) -> None: ...

class EllipseResult(_message.Message):
    __slots__ = ("label", "score", "box", "ellipse", "object_id", "inlier")
    LABEL_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    BOX_FIELD_NUMBER: _ClassVar[int]
    ELLIPSE_FIELD_NUMBER: _ClassVar[int]
    OBJECT_ID_FIELD_NUMBER: _ClassVar[int]
    INLIER_FIELD_NUMBER: _ClassVar[int]
    label: str
    score: float
    box: _containers.RepeatedScalarFieldContainer[float]
    ellipse: Ellipse
    object_id: int
    inlier: bool
    def __init__(self, label: _Optional[str] = ..., score: _Optional[float] = ..., box: _Optional[_Iterable[float]] = ..., ellipse: _Optional[_Union[Ellipse, _Mapping]] = ..., object_id: _Optional[int] = ..., inlier: _Optional[bool] = ...) -> None: ...

class Quality(_message.Message):
    __slots__ = ("num_detections", "num_inliers", "solver", "mean_iou", "log10_nfa", "position_std_m", "orientation_std_deg")
    NUM_DETECTIONS_FIELD_NUMBER: _ClassVar[int]
    NUM_INLIERS_FIELD_NUMBER: _ClassVar[int]
    SOLVER_FIELD_NUMBER: _ClassVar[int]
    MEAN_IOU_FIELD_NUMBER: _ClassVar[int]
    LOG10_NFA_FIELD_NUMBER: _ClassVar[int]
    POSITION_STD_M_FIELD_NUMBER: _ClassVar[int]
    ORIENTATION_STD_DEG_FIELD_NUMBER: _ClassVar[int]
    num_detections: int
    num_inliers: int
    solver: str
    mean_iou: float
    log10_nfa: float
    position_std_m: float
    orientation_std_deg: float
    def __init__(self, num_detections: _Optional[int] = ..., num_inliers: _Optional[int] = ..., solver: _Optional[str] = ..., mean_iou: _Optional[float] = ..., log10_nfa: _Optional[float] = ..., position_std_m: _Optional[float] = ..., orientation_std_deg: _Optional[float] = ...) -> None: ...

class Conventions(_message.Message):
    __slots__ = ("camera_axes", "quaternion", "units", "pixels")
    CAMERA_AXES_FIELD_NUMBER: _ClassVar[int]
    QUATERNION_FIELD_NUMBER: _ClassVar[int]
    UNITS_FIELD_NUMBER: _ClassVar[int]
    PIXELS_FIELD_NUMBER: _ClassVar[int]
    camera_axes: str
    quaternion: str
    units: str
    pixels: str
    def __init__(self, camera_axes: _Optional[str] = ..., quaternion: _Optional[str] = ..., units: _Optional[str] = ..., pixels: _Optional[str] = ...) -> None: ...

class LocalizeResponse(_message.Message):
    __slots__ = ("status", "failure_reason", "pose", "ellipses", "quality", "timings_ms", "scene", "request_id", "conventions", "capture_timestamp", "warnings")
    class TimingsMsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    STATUS_FIELD_NUMBER: _ClassVar[int]
    FAILURE_REASON_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    ELLIPSES_FIELD_NUMBER: _ClassVar[int]
    QUALITY_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_MS_FIELD_NUMBER: _ClassVar[int]
    SCENE_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    CONVENTIONS_FIELD_NUMBER: _ClassVar[int]
    CAPTURE_TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    WARNINGS_FIELD_NUMBER: _ClassVar[int]
    status: str
    failure_reason: str
    pose: Pose
    ellipses: _containers.RepeatedCompositeFieldContainer[EllipseResult]
    quality: Quality
    timings_ms: _containers.ScalarMap[str, float]
    scene: str
    request_id: str
    conventions: Conventions
    capture_timestamp: _struct_pb2.Value
    warnings: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, status: _Optional[str] = ..., failure_reason: _Optional[str] = ..., pose: _Optional[_Union[Pose, _Mapping]] = ..., ellipses: _Optional[_Iterable[_Union[EllipseResult, _Mapping]]] = ..., quality: _Optional[_Union[Quality, _Mapping]] = ..., timings_ms: _Optional[_Mapping[str, float]] = ..., scene: _Optional[str] = ..., request_id: _Optional[str] = ..., conventions: _Optional[_Union[Conventions, _Mapping]] = ..., capture_timestamp: _Optional[_Union[_struct_pb2.Value, _Mapping]] = ..., warnings: _Optional[_Iterable[str]] = ...) -> None: ...

class Problem(_message.Message):
    __slots__ = ("code", "status", "detail")
    CODE_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    DETAIL_FIELD_NUMBER: _ClassVar[int]
    code: str
    status: int
    detail: str
    def __init__(self, code: _Optional[str] = ..., status: _Optional[int] = ..., detail: _Optional[str] = ...) -> None: ...

class LocalizeStreamResponse(_message.Message):
    __slots__ = ("response", "problem")
    RESPONSE_FIELD_NUMBER: _ClassVar[int]
    PROBLEM_FIELD_NUMBER: _ClassVar[int]
    response: LocalizeResponse
    problem: Problem
    def __init__(self, response: _Optional[_Union[LocalizeResponse, _Mapping]] = ..., problem: _Optional[_Union[Problem, _Mapping]] = ...) -> None: ...

class RigidTransform(_message.Message):
    __slots__ = ("position", "orientation", "matrix")
    POSITION_FIELD_NUMBER: _ClassVar[int]
    ORIENTATION_FIELD_NUMBER: _ClassVar[int]
    MATRIX_FIELD_NUMBER: _ClassVar[int]
    position: _containers.RepeatedScalarFieldContainer[float]
    orientation: Quaternion
    matrix: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, position: _Optional[_Iterable[float]] = ..., orientation: _Optional[_Union[Quaternion, _Mapping]] = ..., matrix: _Optional[_Iterable[float]] = ...) -> None: ...

class SessionFrame(_message.Message):
    __slots__ = ("scene", "camera_axes", "session_up", "ellipse_mode", "location_prior", "request_id", "camera", "session_from_camera", "has_detections", "detections", "image", "capture_timestamp", "max_position_std_m", "max_orientation_std_deg")
    SCENE_FIELD_NUMBER: _ClassVar[int]
    CAMERA_AXES_FIELD_NUMBER: _ClassVar[int]
    SESSION_UP_FIELD_NUMBER: _ClassVar[int]
    ELLIPSE_MODE_FIELD_NUMBER: _ClassVar[int]
    LOCATION_PRIOR_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    SESSION_FROM_CAMERA_FIELD_NUMBER: _ClassVar[int]
    HAS_DETECTIONS_FIELD_NUMBER: _ClassVar[int]
    DETECTIONS_FIELD_NUMBER: _ClassVar[int]
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    CAPTURE_TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    MAX_POSITION_STD_M_FIELD_NUMBER: _ClassVar[int]
    MAX_ORIENTATION_STD_DEG_FIELD_NUMBER: _ClassVar[int]
    scene: str
    camera_axes: str
    session_up: _containers.RepeatedScalarFieldContainer[float]
    ellipse_mode: str
    location_prior: LocationPrior
    request_id: str
    camera: Camera
    session_from_camera: RigidTransform
    has_detections: bool
    detections: _containers.RepeatedCompositeFieldContainer[Detection]
    image: bytes
    capture_timestamp: _struct_pb2.Value
    max_position_std_m: float
    max_orientation_std_deg: float
    def __init__(self, scene: _Optional[str] = ..., camera_axes: _Optional[str] = ..., session_up: _Optional[_Iterable[float]] = ..., ellipse_mode: _Optional[str] = ..., location_prior: _Optional[_Union[LocationPrior, _Mapping]] = ..., request_id: _Optional[str] = ..., camera: _Optional[_Union[Camera, _Mapping]] = ..., session_from_camera: _Optional[_Union[RigidTransform, _Mapping]] = ..., has_detections: _Optional[bool] = ..., detections: _Optional[_Iterable[_Union[Detection, _Mapping]]] = ..., image: _Optional[bytes] = ..., capture_timestamp: _Optional[_Union[_struct_pb2.Value, _Mapping]] = ..., max_position_std_m: _Optional[float] = ..., max_orientation_std_deg: _Optional[float] = ...) -> None: ...

class SessionFrameResult(_message.Message):
    __slots__ = ("ellipses", "num_inliers", "capture_timestamp")
    ELLIPSES_FIELD_NUMBER: _ClassVar[int]
    NUM_INLIERS_FIELD_NUMBER: _ClassVar[int]
    CAPTURE_TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    ellipses: _containers.RepeatedCompositeFieldContainer[EllipseResult]
    num_inliers: int
    capture_timestamp: _struct_pb2.Value
    def __init__(self, ellipses: _Optional[_Iterable[_Union[EllipseResult, _Mapping]]] = ..., num_inliers: _Optional[int] = ..., capture_timestamp: _Optional[_Union[_struct_pb2.Value, _Mapping]] = ...) -> None: ...

class SessionQuality(_message.Message):
    __slots__ = ("num_frames", "num_detections", "num_inliers", "num_objects", "solver", "mean_iou", "log10_nfa", "position_std_m", "orientation_std_deg")
    NUM_FRAMES_FIELD_NUMBER: _ClassVar[int]
    NUM_DETECTIONS_FIELD_NUMBER: _ClassVar[int]
    NUM_INLIERS_FIELD_NUMBER: _ClassVar[int]
    NUM_OBJECTS_FIELD_NUMBER: _ClassVar[int]
    SOLVER_FIELD_NUMBER: _ClassVar[int]
    MEAN_IOU_FIELD_NUMBER: _ClassVar[int]
    LOG10_NFA_FIELD_NUMBER: _ClassVar[int]
    POSITION_STD_M_FIELD_NUMBER: _ClassVar[int]
    ORIENTATION_STD_DEG_FIELD_NUMBER: _ClassVar[int]
    num_frames: int
    num_detections: int
    num_inliers: int
    num_objects: int
    solver: str
    mean_iou: float
    log10_nfa: float
    position_std_m: float
    orientation_std_deg: float
    def __init__(self, num_frames: _Optional[int] = ..., num_detections: _Optional[int] = ..., num_inliers: _Optional[int] = ..., num_objects: _Optional[int] = ..., solver: _Optional[str] = ..., mean_iou: _Optional[float] = ..., log10_nfa: _Optional[float] = ..., position_std_m: _Optional[float] = ..., orientation_std_deg: _Optional[float] = ...) -> None: ...

class SessionResponse(_message.Message):
    __slots__ = ("status", "failure_reason", "map_from_session", "pose", "frames", "quality", "timings_ms", "scene", "request_id", "conventions", "warnings")
    class TimingsMsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    STATUS_FIELD_NUMBER: _ClassVar[int]
    FAILURE_REASON_FIELD_NUMBER: _ClassVar[int]
    MAP_FROM_SESSION_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    QUALITY_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_MS_FIELD_NUMBER: _ClassVar[int]
    SCENE_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    CONVENTIONS_FIELD_NUMBER: _ClassVar[int]
    WARNINGS_FIELD_NUMBER: _ClassVar[int]
    status: str
    failure_reason: str
    map_from_session: RigidTransform
    pose: Pose
    frames: _containers.RepeatedCompositeFieldContainer[SessionFrameResult]
    quality: SessionQuality
    timings_ms: _containers.ScalarMap[str, float]
    scene: str
    request_id: str
    conventions: Conventions
    warnings: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, status: _Optional[str] = ..., failure_reason: _Optional[str] = ..., map_from_session: _Optional[_Union[RigidTransform, _Mapping]] = ..., pose: _Optional[_Union[Pose, _Mapping]] = ..., frames: _Optional[_Iterable[_Union[SessionFrameResult, _Mapping]]] = ..., quality: _Optional[_Union[SessionQuality, _Mapping]] = ..., timings_ms: _Optional[_Mapping[str, float]] = ..., scene: _Optional[str] = ..., request_id: _Optional[str] = ..., conventions: _Optional[_Union[Conventions, _Mapping]] = ..., warnings: _Optional[_Iterable[str]] = ...) -> None: ...

class SessionAnswer(_message.Message):
    __slots__ = ("response", "problem")
    RESPONSE_FIELD_NUMBER: _ClassVar[int]
    PROBLEM_FIELD_NUMBER: _ClassVar[int]
    response: SessionResponse
    problem: Problem
    def __init__(self, response: _Optional[_Union[SessionResponse, _Mapping]] = ..., problem: _Optional[_Union[Problem, _Mapping]] = ...) -> None: ...

class ListScenesRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class SceneSummary(_message.Message):
    __slots__ = ("name", "num_objects", "labels", "has_detector", "has_predictor")
    NAME_FIELD_NUMBER: _ClassVar[int]
    NUM_OBJECTS_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    HAS_DETECTOR_FIELD_NUMBER: _ClassVar[int]
    HAS_PREDICTOR_FIELD_NUMBER: _ClassVar[int]
    name: str
    num_objects: int
    labels: _containers.RepeatedScalarFieldContainer[str]
    has_detector: bool
    has_predictor: bool
    def __init__(self, name: _Optional[str] = ..., num_objects: _Optional[int] = ..., labels: _Optional[_Iterable[str]] = ..., has_detector: _Optional[bool] = ..., has_predictor: _Optional[bool] = ...) -> None: ...

class ListScenesResponse(_message.Message):
    __slots__ = ("scenes",)
    SCENES_FIELD_NUMBER: _ClassVar[int]
    scenes: _containers.RepeatedCompositeFieldContainer[SceneSummary]
    def __init__(self, scenes: _Optional[_Iterable[_Union[SceneSummary, _Mapping]]] = ...) -> None: ...

class GetSceneRequest(_message.Message):
    __slots__ = ("name",)
    NAME_FIELD_NUMBER: _ClassVar[int]
    name: str
    def __init__(self, name: _Optional[str] = ...) -> None: ...

class Ellipsoid(_message.Message):
    __slots__ = ("center", "axes", "R")
    CENTER_FIELD_NUMBER: _ClassVar[int]
    AXES_FIELD_NUMBER: _ClassVar[int]
    R_FIELD_NUMBER: _ClassVar[int]
    center: _containers.RepeatedScalarFieldContainer[float]
    axes: _containers.RepeatedScalarFieldContainer[float]
    R: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, center: _Optional[_Iterable[float]] = ..., axes: _Optional[_Iterable[float]] = ..., R: _Optional[_Iterable[float]] = ...) -> None: ...

class SceneObject(_message.Message):
    __slots__ = ("object_id", "category_id", "ellipsoid")
    OBJECT_ID_FIELD_NUMBER: _ClassVar[int]
    CATEGORY_ID_FIELD_NUMBER: _ClassVar[int]
    ELLIPSOID_FIELD_NUMBER: _ClassVar[int]
    object_id: int
    category_id: int
    ellipsoid: Ellipsoid
    def __init__(self, object_id: _Optional[int] = ..., category_id: _Optional[int] = ..., ellipsoid: _Optional[_Union[Ellipsoid, _Mapping]] = ...) -> None: ...

class SceneMap(_message.Message):
    __slots__ = ("name", "units", "up", "category_id_to_label", "objects", "floor", "ceiling")
    class CategoryIdToLabelEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: int
        value: str
        def __init__(self, key: _Optional[int] = ..., value: _Optional[str] = ...) -> None: ...
    NAME_FIELD_NUMBER: _ClassVar[int]
    UNITS_FIELD_NUMBER: _ClassVar[int]
    UP_FIELD_NUMBER: _ClassVar[int]
    CATEGORY_ID_TO_LABEL_FIELD_NUMBER: _ClassVar[int]
    OBJECTS_FIELD_NUMBER: _ClassVar[int]
    FLOOR_FIELD_NUMBER: _ClassVar[int]
    CEILING_FIELD_NUMBER: _ClassVar[int]
    name: str
    units: str
    up: _containers.RepeatedScalarFieldContainer[float]
    category_id_to_label: _containers.ScalarMap[int, str]
    objects: _containers.RepeatedCompositeFieldContainer[SceneObject]
    floor: float
    ceiling: float
    def __init__(self, name: _Optional[str] = ..., units: _Optional[str] = ..., up: _Optional[_Iterable[float]] = ..., category_id_to_label: _Optional[_Mapping[int, str]] = ..., objects: _Optional[_Iterable[_Union[SceneObject, _Mapping]]] = ..., floor: _Optional[float] = ..., ceiling: _Optional[float] = ...) -> None: ...
