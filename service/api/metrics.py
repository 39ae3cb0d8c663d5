"""Prometheus metrics of one server process (REST ``GET /metrics`` shows both transports).

A :class:`Metrics` owns its own registry, so several apps in one process (tests) do not
collide. Names follow Prometheus conventions (``_total`` counters, ``_seconds`` histograms):

* ``reloc_requests_total{transport, method, status}`` — every request; ``status`` is the
  HTTP status (REST) or the gRPC status name;
* ``reloc_request_duration_seconds{transport, method}`` — wall time of answered requests;
* ``reloc_localizations_total{scene, status, solver}`` — pose outcomes;
* ``reloc_stage_duration_seconds{stage}`` — detect / ellipses / pose per frame;
* ``reloc_scenes_loaded``, ``reloc_models_loaded{kind}``, ``reloc_ready``;
* ``reloc_frames_in_flight``, ``reloc_frames_queued``, ``reloc_frames_shed_total{transport}``
  — admission control (:mod:`service.api.admission`);
* ``reloc_frame_phase_seconds{phase}`` — where an answered frame's time went on the server:
  ``body`` (its bytes arriving, REST), ``queue`` (waiting for a slot) and ``compute``, and
  ``answered``: the whole server time of a frame answered 200 / OK (its body's first byte, or
  the call's start, to its answer; 503s and other refusals are not in it);
* ``reloc_event_loop_lag_seconds{transport}`` — how late the event loop runs a timer (a
  loop busy with refusals or parsing would show here first);
* ``reloc_reload_errors_total{kind}`` — maps a reload kept the previous version of (``map``)
  and keys files with refused lines (``keys``); never a file's path.

With API keys on, ``scene`` labels carry a short hash of the scene name instead of the name
(``/metrics`` is open: it must not list the scenes a key protects); :func:`scene_label`
computes it.
"""

from __future__ import annotations

import hashlib

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)

from service.pipeline.localizer import Localizer, LocalizeResult, SessionResult

_LATENCY = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 0.75, 1.0, 2.5, 5.0)
#: The (transport, method) pairs that answer frames: their OK answers are ``answered`` frames.
FRAME_METHODS = {("rest", "POST /v1/localize"), ("grpc", "Localize"),
                 ("grpc", "LocalizeStream")}


class Metrics:
    """The counters, histograms and gauges of one process."""

    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("reloc_requests_total", "Requests by transport, method and "
                                "status", ["transport", "method", "status"], registry=r)
        self.duration = Histogram("reloc_request_duration_seconds", "Request wall time",
                                  ["transport", "method"], buckets=_LATENCY, registry=r)
        self.localizations = Counter("reloc_localizations_total", "Pose outcomes",
                                     ["scene", "status", "solver"], registry=r)
        self.stages = Histogram("reloc_stage_duration_seconds", "Pipeline stage wall time",
                                ["stage"], buckets=_LATENCY, registry=r)
        self.scenes = Gauge("reloc_scenes_loaded", "Scene maps loaded", registry=r)
        self.models = Gauge("reloc_models_loaded", "ONNX models loaded", ["kind"], registry=r)
        self.ready = Gauge("reloc_ready", "1 when serving, 0 while starting or draining",
                           registry=r)
        self.in_flight = Gauge("reloc_frames_in_flight", "Frames being computed", registry=r)
        self.queued = Gauge("reloc_frames_queued", "Frames admitted, waiting for a slot",
                            registry=r)
        self.shed = Counter("reloc_frames_shed_total", "Frames refused as overloaded",
                            ["transport"], registry=r)
        self.reload_errors = Counter("reloc_reload_errors_total", "Files a reload could not "
                                     "load whole (maps: their previous version is kept)",
                                     ["kind"], registry=r)
        self.phases = Histogram("reloc_frame_phase_seconds", "Server time of a frame by "
                                "phase: body, queue, compute; answered: the whole time of a "
                                "frame answered OK", ["phase"], buckets=_LATENCY,
                                registry=r)
        self.loop_lag = Histogram("reloc_event_loop_lag_seconds", "Event loop timer delay",
                                  ["transport"], buckets=_LATENCY, registry=r)
        #: Whether scene labels are hashed (API keys on).
        self.hide_scenes = False

    def describe(self, localizer: Localizer) -> None:
        """Set the gauges of what is loaded."""
        self.scenes.set(len(localizer.scenes))
        for kind in ("detector", "predictor"):
            self.models.labels(kind).set(sum(getattr(m, kind) is not None
                                             for m in localizer.models.values()))

    def request(self, transport: str, method: str, status: str, seconds: float) -> None:
        """Count a request and its duration (an answered frame's in ``answered`` too)."""
        self.requests.labels(transport, method, status).inc()
        self.duration.labels(transport, method).observe(seconds)
        if status in ("200", "OK") and (transport, method) in FRAME_METHODS:
            self.phases.labels("answered").observe(seconds)

    def localized(self, result: LocalizeResult | SessionResult) -> None:
        """Count a pose outcome and observe its stage times.

        A frame's, or a session's (its solver ``session_up`` or ``frame_lifted``).
        """
        report = result.report
        scene = scene_label(result.scene) if self.hide_scenes else result.scene
        self.localizations.labels(scene, "localized" if report.success
                                  else str(report.failure_reason),
                                  str(report.solver or "none")).inc()
        for stage, ms in result.timings_ms.items():
            self.stages.labels(stage).observe(ms / 1e3)

    def render(self) -> bytes:
        """The text exposition format."""
        return bytes(generate_latest(self.registry))


def scene_label(name: str) -> str:
    """The metrics label of a scene when names are hidden: ``sha256:`` and 12 hex digits."""
    return "sha256:" + hashlib.sha256(name.encode("utf-8")).hexdigest()[:12]
