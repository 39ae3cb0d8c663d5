"""Loading the scenes of a folder and serving them (the pieces ``reloc serve`` wires)."""

from __future__ import annotations

import logging
from pathlib import Path

import uvicorn

from service.api.rest.app import create_app
from service.api.settings import Settings
from service.pipeline.localizer import Localizer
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
    """The localizer over the settings' scene folder."""
    return Localizer(load_scenes(settings.scenes_dir),
                     PoseOptions(min_inlier_iou=settings.min_inlier_iou))


def serve(settings: Settings) -> None:
    """Run the REST server until SIGINT/SIGTERM (in-flight requests finish first)."""
    app = create_app(settings, build_localizer(settings))
    uvicorn.run(app, host=settings.host, port=settings.port, log_level="info")
