"""Service settings, validated at start-up (environment variables ``RELOC_*`` or arguments)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

#: Data is found through the settings, relative to the working directory the server starts in
#: (the repository's root for ``make run``; the image sets both to absolute paths), never
#: relative to where the package is installed.
DEFAULT_SCENES = Path("scene_maps")
DEFAULT_SAMPLE = Path("examples") / "demo_frame.jpg"


def available_cpus() -> int:
    """The CPUs this process may run on."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # not on Linux
        return max(os.cpu_count() or 1, 1)


class Settings(BaseSettings):
    """Everything configurable about the server.

    Attributes:
        scenes_dir: folder whose ``*.json`` scene maps are served (default ``scene_maps``,
            relative to the working directory).
        host, port: REST bind address; grpc_port: gRPC port on the same host.
        rest, grpc: serve that transport.
        grpc_workers: threads computing gRPC frames (calls beyond them wait their turn).
        max_concurrency: frames computed at once, both transports together (default: the
            CPUs this process may use).
        max_queue: frames that may wait for a slot (default: four per computing slot);
            beyond, 503 ``overloaded`` / UNAVAILABLE at once.
        max_streams: open ``LocalizeStream`` calls at once; more: RESOURCE_EXHAUSTED.
        max_streams_per_key: open streams of any one API key (or of everyone, keys off).
        grpc_max_calls_per_connection: concurrent calls one gRPC connection may hold.
        grpc_max_connection_age_s: a gRPC connection is closed (gracefully, after
            ``body_timeout_s`` more) at this age, so that no call holds a half-sent message
            in memory for longer.
        stream_idle_s: a stream without a frame for this long ends (DEADLINE_EXCEEDED).
        stream_depth: frames of one ``LocalizeStream`` computed at once (each admitted like
            any frame); the next frames wait unread, so gRPC's flow control pushes back.
        max_body_bytes: request bodies above this get 413 before they are parsed.
        max_requests_in_flight: REST requests being read or answered at once; more get 503
            ``overloaded`` at once.
        max_buffered_bytes: bytes that request bodies of more than 1 MiB may hold together
            while they arrive; a body that would pass it gets 503 ``overloaded``.
        body_idle_timeout_s: the longest wait for the next chunk of a body (408).
        body_timeout_s: the longest a whole body may take to arrive (408).
        max_image_pixels: images above this many pixels get 413.
        max_jpeg_scans: JPEGs of more scans get 413 before they are decoded (libjpeg's
            progressive scripts write 10; each scan is a pass over the image).
        max_detections: requests with more detections get 413.
        min_inlier_iou: IoU a detection needs with its ellipsoid's projection to be an inlier.
        onnx_threads: intra-op threads of each ONNX Runtime session; 0 (the default)
            adapts: the CPUs this process may use for a run alone, one thread for runs
            that overlap (:mod:`service.inference.runtime`).
        blas_threads: threads of the BLAS (OpenBLAS) behind numpy and scipy; 0 keeps the
            library's default (one per CPU). The pose stage's matrices are small (tens of
            rows): with the other CPU busy, as under load, a second BLAS thread only waits
            for it (``make bench-session``, "Time with the other CPUs busy").
        warm_up: run every model once before reporting ready.
        watch: reload whenever a map, a model or the keys file changes (also on SIGHUP).
        log_format: ``json`` (one object per line, an access line per request) or ``text``.
        api_keys_file: the keys file (``NAME:SHA256HEX[:scenes]`` lines); None: no keys, the
            service is open.
        demo_sample: the JPEG the demo page (``GET /demo``) sends when no file is chosen,
            served at ``/demo/sample.jpg`` (absent file: the page asks for one).
    """

    model_config = SettingsConfigDict(env_prefix="RELOC_", frozen=True)

    scenes_dir: Path = DEFAULT_SCENES
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    grpc_port: int = Field(50051, ge=0, le=65535)
    rest: bool = True
    grpc: bool = True
    grpc_workers: int = Field(8, gt=0)
    max_concurrency: int = Field(default_factory=lambda: available_cpus(), gt=0)
    max_queue: int = Field(default_factory=lambda: 4 * available_cpus(), ge=0)
    max_streams: int = Field(64, gt=0)
    max_streams_per_key: int = Field(16, gt=0)
    grpc_max_calls_per_connection: int = Field(32, gt=0)
    grpc_max_connection_age_s: float = Field(300.0, gt=0)
    stream_idle_s: float = Field(60.0, gt=0)
    stream_depth: int = Field(2, gt=0)
    max_body_bytes: int = Field(20 * 1024 * 1024, gt=0)
    max_requests_in_flight: int = Field(256, gt=0)
    max_buffered_bytes: int = Field(96 * 1024 * 1024, gt=0)
    body_idle_timeout_s: float = Field(5.0, gt=0)
    body_timeout_s: float = Field(30.0, gt=0)
    max_image_pixels: int = Field(4096 * 4096, gt=0)
    max_jpeg_scans: int = Field(64, gt=0)
    max_detections: int = Field(256, gt=0)
    min_inlier_iou: float = Field(0.5, gt=0, le=1)
    onnx_threads: int = Field(0, ge=0)
    blas_threads: int = Field(1, ge=0)
    warm_up: bool = True
    api_keys_file: Path | None = None
    log_format: Literal["json", "text"] = "json"
    watch: bool = False
    demo_sample: Path = DEFAULT_SAMPLE
