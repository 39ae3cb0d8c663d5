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
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.api import logs
from service.api.access import Keys, Principal
from service.api.admission import Admission, Cancelled, Ticket
from service.api.convert import to_query, to_response
from service.api.errors import ApiError
from service.api.images import decode_image
from service.api.metrics import Metrics
from service.api.registry import Registry, fixed
from service.api.schemas import LocalizeFields, LocalizeResponse, SceneSummary
from service.api.settings import Settings
from service.pipeline.localizer import LocalizeError, Localizer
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
    if raw_image is None:
        return None
    image = decode_image(raw_image, settings, (req.camera.width, req.camera.height))
    if image.shape[1] != req.camera.width or image.shape[0] != req.camera.height:
        raise ApiError(422, "image_size_mismatch",
                       f"image is {image.shape[1]}x{image.shape[0]} but camera says "
                       f"{req.camera.width}x{req.camera.height}")
    return image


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
