"""Loading the scenes of a folder and serving them (the pieces ``reloc serve`` wires)."""

from __future__ import annotations

import ipaddress
import logging
import signal
import socket
import threading
from collections.abc import Callable
from pathlib import Path
from types import FrameType

import uvicorn

from service.api.access import Keys
from service.api.admission import Admission
from service.api.grpc.server import create_server, stop_server
from service.api.metrics import Metrics
from service.api.rest.app import Lifecycle, create_app
from service.api.settings import Settings
from service.pipeline.localizer import Localizer
from service.pipeline.models import load_scene_models, warm_up
from service.pose.estimate import warm_up as pose_warm_up
from service.pose.types import PoseOptions
from service.scene.scene_map import SceneMap, load_scene_map

log = logging.getLogger(__name__)


def load_scenes(folder: Path) -> dict[str, SceneMap]:
    """Every ``*.json`` scene map directly in ``folder``, by name; invalid files are errors."""
    if not folder.is_dir():
        raise ValueError(f"scene folder {folder} does not exist")
    scenes: dict[str, SceneMap] = {}
    for path in sorted(folder.glob("*.json")):
        scene = load_scene_map(path)
        if scene.name in scenes:
            raise ValueError(f"{path}: scene name {scene.name!r} is used twice")
        scenes[scene.name] = scene
        log.info("loaded scene %s (%d objects) from %s", scene.name, len(scene.objects), path)
    if not scenes:
        raise ValueError(f"no scene map (*.json) in {folder}")
    return scenes


def build_localizer(settings: Settings) -> Localizer:
    """The localizer over the settings' scene folder, with every scene's models loaded.

    Each model gets one ONNX Runtime session; the models and the compiled pose kernels are
    warmed up here (before any transport reports ready) unless ``settings.warm_up`` is off.
    """
    scenes = load_scenes(settings.scenes_dir)
    if settings.warm_up:
        log.info("pose kernels ready in %.1f s", pose_warm_up())
    models = {}
    for name, scene in scenes.items():
        if not scene.models:
            continue
        loaded = load_scene_models(scene, settings.onnx_threads)
        if settings.warm_up:
            warm_up(loaded)
        models[name] = loaded
        log.info("scene %s: detector %s, predictor %s", name,
                 "yes" if loaded.detector else "no", "yes" if loaded.predictor else "no")
    return Localizer(scenes, PoseOptions(min_inlier_iou=settings.min_inlier_iou), models)


class _Uvicorn(uvicorn.Server):
    """uvicorn's server, telling the process to drain as soon as a signal arrives."""

    def __init__(self, config: uvicorn.Config, on_exit: Callable[[], None]) -> None:
        super().__init__(config)
        self.on_exit = on_exit

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        """Flip readiness (REST 503, gRPC NOT_SERVING), then let uvicorn drain and stop."""
        self.on_exit()
        super().handle_exit(sig, frame)


def serve(settings: Settings) -> None:
    """Run REST and/or gRPC until SIGINT/SIGTERM; in-flight requests finish first.

    On the signal, REST ``/health/ready`` answers 503 and gRPC health turns NOT_SERVING
    before either server stops. Both transports share one :class:`Metrics`.
    """
    if not (settings.rest or settings.grpc):
        raise ValueError("nothing to serve: both REST and gRPC are disabled")
    localizer = build_localizer(settings)
    _say_who_may_call(settings)
    metrics, lifecycle = Metrics(), Lifecycle()
    admission = Admission(settings.max_concurrency, settings.max_queue, metrics)  # both share
    grpc_server = None
    if settings.grpc:
        grpc_server = create_server(settings, localizer,
                                    f"{settings.host}:{settings.grpc_port}", metrics, admission)

    def drain() -> None:
        lifecycle.draining = True
        if grpc_server is not None:
            grpc_server[0].enter_graceful_shutdown()

    # uvicorn re-raises the signal it shut down on once its handlers are restored; with the
    # default handlers that would kill the process before gRPC has drained, so hold these.
    held = {sig: signal.signal(sig, lambda *_: None) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        if settings.rest:
            app = create_app(settings, localizer, metrics, lifecycle, admission)
            config = uvicorn.Config(app, host=settings.host, port=settings.port,
                                    log_level="info", log_config=None,
                                    access_log=False)  # reloc.access writes one line each
            _Uvicorn(config, drain).run()  # returns after a graceful shutdown
        else:
            _wait_for_signal()
            drain()
    finally:
        if grpc_server is not None:
            stop_server(grpc_server[0], grpc_server[2])
        for sig, handler in held.items():
            signal.signal(sig, handler)


def _say_who_may_call(settings: Settings) -> None:
    """Log whether keys are required (key names only).

    An open service that listens beyond loopback says so with a warning.
    """
    keys = Keys.load(settings.api_keys_file)
    if keys.enabled:
        log.info("API keys required: %d keys (%s)", len(keys.keys),
                 ", ".join(k.name for k in keys.keys))
    elif not ipaddress.ip_address(_resolve(settings.host)).is_loopback:
        log.warning("no API keys (--api-keys): anyone who reaches %s may localize against "
                    "every scene", settings.host)


def _resolve(host: str) -> str:
    try:
        return socket.gethostbyname(host)
    except OSError:
        return "0.0.0.0"  # unresolvable: assume the worst


def _wait_for_signal() -> None:
    """Block until SIGINT or SIGTERM."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    stop.wait()
