"""Loading the scenes of a folder and serving them (the pieces ``reloc serve`` wires)."""

from __future__ import annotations

import logging
import signal
import threading
from pathlib import Path

import uvicorn

from service.api.grpc.server import create_server, stop_server
from service.api.rest.app import create_app
from service.api.settings import Settings
from service.pipeline.localizer import Localizer
from service.pipeline.models import load_scene_models, warm_up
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

    Each model gets one ONNX Runtime session, warmed up here (before any transport reports
    ready) unless ``settings.warm_up`` is off.
    """
    scenes = load_scenes(settings.scenes_dir)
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


def serve(settings: Settings) -> None:
    """Run REST and/or gRPC until SIGINT/SIGTERM; in-flight requests finish first.

    gRPC health turns NOT_SERVING before its server stops.
    """
    if not (settings.rest or settings.grpc):
        raise ValueError("nothing to serve: both REST and gRPC are disabled")
    localizer = build_localizer(settings)
    grpc_server = None
    if settings.grpc:
        grpc_server = create_server(settings, localizer, f"{settings.host}:{settings.grpc_port}")
    try:
        if settings.rest:
            uvicorn.run(create_app(settings, localizer), host=settings.host, port=settings.port,
                        log_level="info")  # returns after a graceful SIGINT/SIGTERM shutdown
        else:
            _wait_for_signal()
    finally:
        if grpc_server is not None:
            stop_server(grpc_server[0], grpc_server[2])


def _wait_for_signal() -> None:
    """Block until SIGINT or SIGTERM."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    stop.wait()
