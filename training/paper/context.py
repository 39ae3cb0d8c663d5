"""What every experiment of :mod:`training.paper` is given."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from service.pipeline.localizer import Localizer
from service.pipeline.models import SceneModels
from service.scene.dataset import PosedImage
from service.scene.scene_map import SceneMap


@dataclass
class Context:
    """The output folder, quick or not, and the demo world's scene, models and test frames.

    The demo-world experiments use all of it; the room world's (:mod:`training.paper.room`)
    render, map and train their own world in ``output / "room"``.
    """

    output: Path
    quick: bool
    scene: SceneMap
    models: SceneModels
    frames: list[PosedImage]

    @property
    def localizer(self) -> Localizer:
        """A localizer of the context's scene and models."""
        return Localizer({self.scene.name: self.scene}, models={self.scene.name: self.models})
