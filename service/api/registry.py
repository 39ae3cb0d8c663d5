"""What the service serves, swapped whole on reload (``docs/conventions.md``, Reload).

A request takes one :class:`Serving` snapshot when it starts (:attr:`Registry.now`) and uses
it to the end, so in-flight requests finish on what they started with while a reload builds
the next snapshot beside it. :meth:`Registry.reload` re-reads the scenes folder and the keys
file: each new or changed map is validated and its models loaded and warmed up before the
swap; a file that fails keeps its scene's previous version (a new one stays absent), with the
error in the log and in ``reloc_reload_errors_total``; a deleted file unloads its scene; an
unchanged one (same size and modification time, its models too) is reused as it is.
``SIGHUP`` and ``reloc serve --watch`` call it (:mod:`service.api.serve`).

Only regular files are read (a FIFO named ``*.json`` would block every later reload), a map
larger than ``MAX_MAP_BYTES`` is refused unread, and the keys file is read line by line: the
valid lines take effect and each bad one is refused and logged, so that a revocation is
never lost to a typo in the same edit; a keys file that went away leaves no key valid.
Errors are counted by kind (``map``, ``keys``), never by a file's path.
"""

from __future__ import annotations

import logging
import stat
import threading
from dataclasses import dataclass, field
from pathlib import Path

from service.api.access import Keys
from service.api.metrics import Metrics
from service.pipeline.localizer import Localizer
from service.pipeline.models import SceneModels, load_scene_models, warm_up
from service.pose.types import PoseOptions
from service.scene.scene_map import SceneMap, load_scene_map

log = logging.getLogger(__name__)

Stamp = tuple[tuple[str, int, int], ...]  # (path, size, mtime_ns) of a map and its models
#: A scene map larger than this is refused without being read (a thousand-object venue is
#: under 1 MB).
MAX_MAP_BYTES = 16 << 20


@dataclass(frozen=True)
class Serving:
    """One consistent state: the scenes with their models, and the keys."""

    localizer: Localizer
    keys: Keys


@dataclass
class _Loaded:
    """A scene as loaded from its file, with the stamp that tells whether it changed."""

    scene: SceneMap
    models: SceneModels | None
    stamp: Stamp


@dataclass
class ReloadReport:
    """What a reload did (also logged)."""

    loaded: list[str] = field(default_factory=list)
    unchanged: list[str] = field(default_factory=list)
    unloaded: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)  # file name -> error


def _stamp(paths: list[Path]) -> Stamp:
    out = []
    for p in paths:
        st = p.stat()
        out.append((str(p), st.st_size, st.st_mtime_ns))
    return tuple(out)


class Registry:
    """The current :class:`Serving`, and how to reload it from the settings' files.

    Args:
        serving: the first state.
        scenes_dir: the folder to reload from (None: a fixed state, for tests).
        keys_file: the keys file to reload (None: keys off).
        options: pose options of every localizer built here.
        onnx_threads, warm: model loading (as :func:`build_registry`).
        metrics: where reload errors are counted and loaded scenes shown.
    """

    def __init__(self, serving: Serving, scenes_dir: Path | None = None,
                 keys_file: Path | None = None, options: PoseOptions | None = None,
                 onnx_threads: int = 0, warm: bool = True, metrics: Metrics | None = None,
                 loaded: dict[Path, _Loaded] | None = None) -> None:
        self._now = serving
        self.scenes_dir, self.keys_file = scenes_dir, keys_file
        self.options = options or PoseOptions()
        self.onnx_threads, self.warm, self.metrics = onnx_threads, warm, metrics
        self._loaded = dict(loaded or {})
        self._lock = threading.Lock()  # one reload at a time

    @property
    def now(self) -> Serving:
        """The state a request starting now uses (take it once per request)."""
        return self._now

    def reload(self) -> ReloadReport:
        """Re-read the scenes folder and the keys file; swap when all is loaded and warm."""
        with self._lock:
            report = ReloadReport()
            loaded = self._reload_scenes(report)
            keys = self._reload_keys(report)
            scenes = {v.scene.name: v.scene for v in loaded.values()}
            models = {v.scene.name: v.models for v in loaded.values() if v.models is not None}
            self._loaded = loaded
            self._now = Serving(Localizer(scenes, self.options, models), keys)
            if self.metrics is not None:
                self.metrics.describe(self._now.localizer)
                for name in report.failed:
                    kind = "keys" if name == KEYS_ENTRY else "map"
                    self.metrics.reload_errors.labels(kind).inc()
            log.info("reload: %d loaded, %d unchanged, %d unloaded, %d failed",
                     len(report.loaded), len(report.unchanged), len(report.unloaded),
                     len(report.failed))
            return report

    def _reload_scenes(self, report: ReloadReport) -> dict[Path, _Loaded]:
        if self.scenes_dir is None:
            return self._loaded
        out: dict[Path, _Loaded] = {}
        names: dict[str, Path] = {}
        for path in sorted(self.scenes_dir.glob("*.json")):
            previous = self._loaded.get(path)
            try:
                _check_map_file(path)
                entry = self._load(path, previous)
                if entry.scene.name in names:
                    raise ValueError(f"scene name {entry.scene.name!r} is also used by "
                                     f"{names[entry.scene.name].name}")
            except Exception as exc:  # any failure keeps the previous version of this file
                report.failed[path.name] = str(exc)
                log.error("reload: %s failed, %s: %s", path.name, "keeping its previous "
                          "version" if previous else "not loaded", exc)
                if previous is not None and previous.scene.name not in names:
                    out[path], names[previous.scene.name] = previous, path
                continue
            (report.unchanged if entry is previous else report.loaded).append(entry.scene.name)
            out[path], names[entry.scene.name] = entry, path
        report.unloaded = sorted(v.scene.name for p, v in self._loaded.items() if p not in out)
        return out

    def _load(self, path: Path, previous: _Loaded | None) -> _Loaded:
        """A map file and its models, reused when nothing changed."""
        if previous is not None:
            try:
                if _stamp([path, *previous.scene.models.values()]) == previous.stamp:
                    return previous
            except OSError:
                pass  # a model file went away: load anew (and fail there)
        scene = load_scene_map(path)
        models = None
        if scene.models:
            models = load_scene_models(scene, self.onnx_threads)
            if self.warm:
                warm_up(models)
            log.info("scene %s: detector %s, predictor %s", scene.name,
                     "yes" if models.detector else "no", "yes" if models.predictor else "no")
        log.info("loaded scene %s (%d objects) from %s", scene.name, len(scene.objects), path)
        return _Loaded(scene, models, _stamp([path, *scene.models.values()]))

    def _reload_keys(self, report: ReloadReport) -> Keys:
        """The keys file's valid lines; none valid when it cannot be read (fail closed)."""
        if self.keys_file is None:
            return Keys()
        try:
            keys, problems = Keys.parse(self.keys_file)
        except (OSError, UnicodeDecodeError) as exc:
            report.failed[KEYS_ENTRY] = str(exc)
            log.error("reload: the keys file cannot be read, no key is valid until it can: %s",
                      exc)
            return Keys((), enabled=True)
        if problems:
            report.failed[KEYS_ENTRY] = "; ".join(problems)
            for problem in problems:
                log.error("reload: keys file line refused (its key is not valid): %s", problem)
        return keys


#: The report's entry of the keys file (a fixed name: paths are not shown).
KEYS_ENTRY = "keys file"


def _check_map_file(path: Path) -> None:
    """Refuse what a map file must not be: not a regular file, or larger than the limit."""
    info = path.stat()
    if not stat.S_ISREG(info.st_mode):
        raise ValueError("not a regular file (a FIFO or a device would block the reload)")
    if info.st_size > MAX_MAP_BYTES:
        raise ValueError(f"{info.st_size} bytes: larger than {MAX_MAP_BYTES} (a map of "
                         "thousands of objects is under a megabyte)")


def build_registry(scenes_dir: Path, keys_file: Path | None, options: PoseOptions,
                   onnx_threads: int, warm: bool, metrics: Metrics | None = None) -> Registry:
    """The first state, loaded as a reload would (but every failure is an error)."""
    empty = Serving(Localizer({}, options), Keys.load(keys_file))
    registry = Registry(empty, scenes_dir, keys_file, options, onnx_threads, warm, metrics)
    if not scenes_dir.is_dir():
        raise ValueError(f"scene folder {scenes_dir} does not exist")
    report = registry.reload()
    if report.failed:
        raise ValueError("; ".join(f"{k}: {v}" for k, v in report.failed.items()))
    if not registry.now.localizer.scenes:
        raise ValueError(f"no scene map (*.json) in {scenes_dir}")
    return registry


def fixed(localizer: Localizer, keys: Keys) -> Registry:
    """A registry that never reloads (what tests and embedders pass a localizer for)."""
    return Registry(Serving(localizer, keys))
