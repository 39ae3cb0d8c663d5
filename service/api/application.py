"""The service's use cases, whichever transport carries them.

REST (:mod:`service.api.rest.app`) and gRPC (:mod:`service.api.grpc.server`) are thin
adapters over one :class:`Application`: it authenticates a caller from its headers or
metadata, admits a frame (or refuses it at once), computes it on a slot, counts it, and
lists and looks up the scenes the caller may see. The adapters only turn bytes into the
request model and the answer back into bytes, and map an :class:`ApiError` through the one
table of :mod:`service.api.errors`.

Cheap checks come before expensive work: the key before the body is read (REST), the
frame admitted before it is parsed (once its body is in: a slow body holds no slot),
detections counted before they are converted, an image's header read before its pixels
(:mod:`service.api.images`).
"""

from __future__ import annotations

import gc
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.api import logs
from service.api.access import Keys, Principal
from service.api.admission import Admission, Cancelled, Ticket
from service.api.convert import (
    to_query,
    to_response,
    to_session_query,
    to_session_response,
)
from service.api.errors import ApiError
from service.api.images import decode_image
from service.api.metrics import Metrics
from service.api.registry import Registry, fixed
from service.api.schemas import (
    MAX_SESSION_FRAMES,
    LocalizeFields,
    LocalizeResponse,
    LocalizeSessionFields,
    LocalizeSessionResponse,
    SceneSummary,
    SessionFrameFields,
)
from service.api.settings import Settings
from service.pipeline.localizer import LocalizeError, Localizer, PreparedFrame
from service.scene.scene_map import SceneMap


@dataclass
class Lifecycle:
    """Whether the process still takes work; ``draining`` flips first on shutdown."""

    draining: bool = False


def check_detection_count(count: int, settings: Settings) -> None:
    """413 ``too_many_detections`` before any detection is converted or validated."""
    if count > settings.max_detections:
        raise ApiError(413, "too_many_detections",
                       f"{count} detections: more than {settings.max_detections}")


def checked_image(req: LocalizeFields, raw_image: bytes | None,
                  settings: Settings) -> np.ndarray | None:
    """Enforce the per-request limits and decode the image, if any."""
    if req.detections is not None:
        check_detection_count(len(req.detections), settings)
    return decoded(raw_image, (req.camera.width, req.camera.height), settings)


def check_session_size(frames: int, detections: int, settings: Settings) -> None:
    """413 before anything is converted or decoded: frames or detections past the limits.

    ``too_many_frames`` past :data:`MAX_SESSION_FRAMES`; ``too_many_detections`` past
    ``max_detections`` over all the frames.
    """
    if frames > MAX_SESSION_FRAMES:
        raise ApiError(413, "too_many_frames",
                       f"{frames} frames: a session holds at most {MAX_SESSION_FRAMES}")
    check_detection_count(detections, settings)


def decoded(raw_image: bytes | None, camera: tuple[int, int], settings: Settings,
            where: str = "image") -> np.ndarray | None:
    """A frame's raw image decoded within the limits, checked against its camera's size."""
    if raw_image is None:
        return None
    image = decode_image(raw_image, settings, camera)
    if image.shape[1] != camera[0] or image.shape[0] != camera[1]:
        raise ApiError(422, "image_size_mismatch",
                       f"{where} is {image.shape[1]}x{image.shape[0]} but its camera says "
                       f"{camera[0]}x{camera[1]}")
    return image


class SessionWindow:
    """What one session stream keeps between its frames (its only state; the server none).

    Attributes:
        fields: the session's fields, from its first frame (scene resolved); None before.
        frames: the last :data:`MAX_SESSION_FRAMES` frames, prepared, with their fields.
    """

    def __init__(self) -> None:
        self.fields: LocalizeSessionFields | None = None
        self.frames: deque[tuple[PreparedFrame, SessionFrameFields]] = deque(
            maxlen=MAX_SESSION_FRAMES)


#: Requests this large make the process collect its cyclic garbage after them.
LARGE_REQUEST_BYTES = 1 << 20


class Application:
    """Authentication, admission, computing, counting and the scenes, for every transport.

    Args:
        settings: the limits.
        registry: what is served (scenes, models, keys), reloadable.
        metrics: the process's metrics, shared by the transports.
        admission: the computing slots and the queue, shared by the transports.
        lifecycle: whether the process is draining.
    """

    def __init__(self, settings: Settings, registry: Registry, metrics: Metrics | None = None,
                 admission: Admission | None = None, lifecycle: Lifecycle | None = None
                 ) -> None:
        self.settings, self.registry = settings, registry
        self.metrics = metrics or Metrics()
        self.admission = admission or Admission(settings.max_concurrency, settings.max_queue,
                                                self.metrics)
        self.lifecycle = lifecycle or Lifecycle()
        self.metrics.describe(registry.now.localizer)
        self.metrics.hide_scenes = registry.now.keys.enabled
        self._collect_lock = threading.Lock()
        self._collected_at = 0.0

    def authenticate(self, headers: Iterable[tuple[str, str]]) -> Principal:
        """The caller of a request with these header (or metadata) pairs.

        Raises:
            ApiError: 401 ``unauthorized`` when keys are on and no valid one was sent, or
            several were.
        """
        return self.registry.now.keys.authenticate(headers)

    def admit(self, transport: str) -> Ticket:
        """A ticket for one frame, or 503 ``overloaded`` at once (:mod:`.admission`)."""
        return self.admission.admit(transport)

    def localize(self, ticket: Ticket, caller: Principal, req: LocalizeFields,
                 image: bytes | None, deadline: float | None = None,
                 cancelled: Callable[[], bool] | None = None) -> LocalizeResponse:
        """Compute one frame once a slot is free (blocking: call it on a worker thread).

        Args:
            ticket: the frame's admission (left by the caller of this method).
            caller: who sent it (its scenes).
            req: the validated request.
            image: the raw image bytes, if any.
            deadline: ``time.monotonic()`` after which the frame is dropped uncomputed.
            cancelled: tells whether the caller went away (then nothing is computed).

        Raises:
            ApiError: the frame cannot be served (a problem with a stable code).
            Cancelled: the caller went away while the frame waited.
        """
        with ticket.slot(deadline):
            if cancelled is not None and cancelled():
                raise Cancelled
            localizer = self.registry.now.localizer  # this frame's, whatever reloads
            req = req.model_copy(update={"scene": caller.scene(req.scene, localizer.scenes)})
            decoded = checked_image(req, image, self.settings)
            try:
                result = localizer.localize(to_query(req, decoded))
            except LocalizeError as exc:
                raise ApiError.from_localize(exc) from exc
            self.metrics.localized(result)
            return to_response(result, req)

    def localize_session(self, ticket: Ticket, caller: Principal, req: LocalizeSessionFields,
                         images: list[bytes | None], deadline: float | None = None,
                         cancelled: Callable[[], bool] | None = None
                         ) -> LocalizeSessionResponse:
        """Align one AR session once a slot is free (blocking, as :meth:`localize`).

        Args:
            ticket: the session's admission (one, whatever its frames).
            caller: who sent it.
            req: the validated session.
            images: each frame's raw image bytes, or None (as many as ``req.frames``).
            deadline: ``time.monotonic()`` after which it is dropped uncomputed.
            cancelled: tells whether the caller went away.

        Raises:
            ApiError: the session cannot be served.
            Cancelled: the caller went away while it waited.
        """
        check_session_size(len(req.frames), sum(len(f.detections or ()) for f in req.frames),
                           self.settings)
        with ticket.slot(deadline):
            if cancelled is not None and cancelled():
                raise Cancelled
            localizer = self.registry.now.localizer
            req = req.model_copy(update={"scene": caller.scene(req.scene, localizer.scenes)})
            frames = [decoded(raw, (f.camera.width, f.camera.height), self.settings,
                              f"frames[{i}].image")
                      for i, (f, raw) in enumerate(zip(req.frames, images, strict=True))]
            try:
                result = localizer.localize_session(to_session_query(req, frames))
            except LocalizeError as exc:
                raise ApiError.from_localize(exc) from exc
            self.metrics.localized(result)
            return to_session_response(result, req)

    def session_frame(self, ticket: Ticket, caller: Principal, req: LocalizeSessionFields,
                      image: bytes | None, window: SessionWindow,
                      cancelled: Callable[[], bool] | None = None) -> LocalizeSessionResponse:
        """One more frame of a session stream, and the alignment of its window (blocking).

        The frame (``req.frames``, exactly one) runs through the networks once and joins the
        window; the alignment is computed over the window's frames. Frames prepared against
        a map that was reloaded since leave the window, and the oldest leave while the
        window holds more than ``max_detections`` detections (a request's bound, so that a
        stream costs no more than one session). A frame that fails joins nothing.

        Args:
            ticket: the frame's admission.
            caller: who sent it.
            req: the session's fields with this one frame.
            image: the frame's raw image, if any.
            window: the stream's state (changed only when the frame is used).
            cancelled: tells whether the caller went away.

        Raises:
            ApiError: the frame cannot be used (422 ``session_changed``: another scene).
            Cancelled: the caller went away while the frame waited.
        """
        (frame,) = req.frames
        check_session_size(1, len(frame.detections or ()), self.settings)
        with ticket.slot():
            if cancelled is not None and cancelled():
                raise Cancelled
            localizer = self.registry.now.localizer
            req = req.model_copy(update={"scene": caller.scene(req.scene, localizer.scenes)})
            if window.fields is not None and req.scene != window.fields.scene:
                raise ApiError(422, "session_changed", f"scene {req.scene!r}: this session "
                               f"is of scene {window.fields.scene!r}")
            pixels = decoded(image, (frame.camera.width, frame.camera.height), self.settings)
            query = to_session_query(req, [pixels])
            try:
                prepared = localizer.prepare_frame(query, query.frames[0])
            except LocalizeError as exc:
                raise ApiError.from_localize(exc) from exc
            window.fields = window.fields or req
            kept = [(p, f) for p, f in window.frames if p.scene is prepared.scene]
            kept.append((prepared, frame))
            while sum(len(p.detections) for p, _ in kept) > self.settings.max_detections:
                kept.pop(0)  # as for one request: max_detections over the frames aligned
            window.frames.clear()
            window.frames.extend(kept)
            session = req.model_copy(update={"frames": [f for _, f in window.frames]})
            try:
                result = localizer.align(to_session_query(session, [None] * len(window.frames)),
                                         [p for p, _ in window.frames])
            except LocalizeError as exc:
                raise ApiError.from_localize(exc) from exc
            self.metrics.localized(result)
            return to_session_response(result, session)

    def scenes(self, caller: Principal) -> list[SceneSummary]:
        """The loaded scenes the caller may use."""
        return [SceneSummary(name=s.name, num_objects=len(s.objects),
                             labels=sorted(set(s.category_id_to_label.values())),
                             has_detector="detector" in s.models,
                             has_predictor="predictor" in s.models)
                for s in self.registry.now.localizer.scenes.values() if caller.may_use(s.name)]

    def scene(self, caller: Principal, name: str | None) -> SceneMap:
        """One scene map the caller may use (404 ``unknown_scene`` otherwise)."""
        localizer = self.registry.now.localizer
        try:
            return localizer.scene(caller.scene(name, localizer.scenes))
        except LocalizeError as exc:
            raise ApiError.from_localize(exc) from exc

    def readiness(self) -> tuple[str | None, int]:
        """(Why the process is not ready, or None; how many scenes are loaded)."""
        scenes = len(self.registry.now.localizer.scenes)
        if self.lifecycle.draining:
            return "shutting_down", scenes
        return ("no_scenes" if not scenes else None), scenes

    def collect_after(self, size: int) -> None:
        """After a request of ``size`` bytes: collect cyclic garbage if it was large.

        The transports' frames and tracebacks form reference cycles that hold a request's
        bytes (20 MB at most) until Python's cyclic collector next runs, which counts
        objects, not bytes: a client sending large messages that fail would grow the
        process by hundreds of MB before it ran. A full collection after a large request,
        at most once a second, bounds that; ``reloc serve`` freezes the start-up objects
        (:func:`gc.freeze`), so it costs a few ms.
        """
        if size < LARGE_REQUEST_BYTES:
            return
        now = time.monotonic()
        with self._collect_lock:
            if now - self._collected_at < 1.0:
                return
            self._collected_at = now
        gc.collect()

    @staticmethod
    def summary(answer: LocalizeResponse) -> dict[str, Any]:
        """The access-log fields of an answer."""
        return logs.summary(answer.request_id, answer.scene, answer.status,
                            answer.quality.solver, answer.quality.num_inliers,
                            answer.timings_ms)


class CancelFlag:
    """Set once by a transport's callback when its caller goes away (thread-safe)."""

    def __init__(self) -> None:
        self._event = threading.Event()

    def set(self, *_: object) -> None:
        """Mark the call cancelled (any arguments are ignored: a callback)."""
        self._event.set()

    def __call__(self) -> bool:
        """Whether the caller went away."""
        return self._event.is_set()


def application_of(settings: Settings, target: Localizer | Registry | Application,
                   metrics: Metrics | None = None, admission: Admission | None = None
                   ) -> Application:
    """The application a transport serves: given, or over a registry or a fixed localizer."""
    if isinstance(target, Application):
        return target
    registry = target if isinstance(target, Registry) else fixed(
        target, Keys.load(settings.api_keys_file))
    return Application(settings, registry, metrics, admission)
