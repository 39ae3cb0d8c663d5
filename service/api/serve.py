"""Loading the scenes of a folder and serving them (the pieces ``reloc serve`` wires)."""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import ipaddress
import logging
import os
import signal
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import FrameType

import uvicorn
from threadpoolctl import threadpool_info, threadpool_limits

import service
from service.api.access import Keys
from service.api.application import Application
from service.api.grpc.server import create_server, stop_server
from service.api.metrics import Metrics
from service.api.registry import Registry, build_registry
from service.api.rest.app import create_app
from service.api.settings import Settings
from service.pipeline.localizer import Localizer
from service.pose.estimate import warm_up as pose_warm_up
from service.pose.types import PoseOptions

log = logging.getLogger(__name__)


def build_localizer(settings: Settings) -> Localizer:
    """The localizer over the settings' scene folder, with every scene's models loaded.

    Loaded as :func:`service.api.registry.build_registry` loads (the one way scenes are
    loaded); the compiled pose kernels and the models are warmed up here (before any
    transport reports ready) unless ``settings.warm_up`` is off.
    """
    if settings.warm_up:
        _warm_pose_kernels()
    return _registry(settings).now.localizer


def _warm_pose_kernels() -> None:
    """Compile (or load) the pose kernels, saying first which and about how long."""
    if kernels_cached():
        log.info("loading the compiled pose kernels (a few seconds)")
    else:
        log.warning("compiling the pose kernels: 1-2 min on the first start after an install "
                    "(numba caches them; `make` does it at install; the ports open after)")
    log.info("pose kernels ready in %.1f s", pose_warm_up())


def kernels_cached() -> bool:
    """Whether numba's cache holds compiled kernels of this package (index files)."""
    where = os.environ.get("NUMBA_CACHE_DIR")
    roots = [Path(where)] if where else [Path(service.__file__).resolve().parent]
    return any(any(root.rglob("*.nbi")) for root in roots if root.is_dir())


def _registry(settings: Settings, metrics: Metrics | None = None) -> Registry:
    return build_registry(settings.scenes_dir, settings.api_keys_file,
                          PoseOptions(min_inlier_iou=settings.min_inlier_iou),
                          settings.onnx_threads, settings.warm_up, metrics)


class _Uvicorn(uvicorn.Server):
    """uvicorn's server, telling the process to drain as soon as a signal arrives."""

    def __init__(self, config: uvicorn.Config, on_exit: Callable[[], None]) -> None:
        super().__init__(config)
        self.on_exit = on_exit

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        """Flip readiness (REST 503, gRPC NOT_SERVING), then let uvicorn drain and stop."""
        self.on_exit()
        super().handle_exit(sig, frame)


def limit_blas_threads(threads: int) -> list[dict[str, object]]:
    """Every BLAS numpy and scipy load, held to ``threads`` threads (0: left as it is).

    scipy's linear algebra is loaded first (numpy and scipy each ship an OpenBLAS), so
    that both are limited. Returns threadpoolctl's description of them, as limited.
    """
    import scipy.linalg  # noqa: F401  (loads scipy's OpenBLAS)

    if threads:
        threadpool_limits(limits=threads, user_api="blas")
    info: list[dict[str, object]] = threadpool_info()
    return info


def return_large_buffers_to_the_system() -> bool:
    """Glibc's allocator: buffers of 1 MiB and more mapped apart and returned when freed.

    By default glibc raises its mmap threshold after each large buffer is freed (up to 32
    MiB), so that a request body of 20 MB is then carved from a thread's heap and stays
    resident after the request; with the threshold fixed, nine 20 MB gRPC messages left
    350 MB behind before and ~70 MB after (``tests/api/test_hostile.py``). A no-op off glibc.
    """
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        m_mmap_threshold, m_arena_max = -3, -8
        return bool(libc.mallopt(m_mmap_threshold, 1 << 20)
                    and libc.mallopt(m_arena_max, 4))
    except (OSError, AttributeError):
        return False


def serve(settings: Settings) -> None:
    """Run REST and/or gRPC until SIGINT/SIGTERM; in-flight requests finish first.

    On the signal, REST ``/health/ready`` answers 503 and gRPC health turns NOT_SERVING
    before either server stops. Both transports share one :class:`Metrics`.
    """
    if not (settings.rest or settings.grpc):
        raise ValueError("nothing to serve: both REST and gRPC are disabled")
    return_large_buffers_to_the_system()
    limit_blas_threads(settings.blas_threads)
    metrics = Metrics()
    if settings.warm_up:
        _warm_pose_kernels()
    registry = _registry(settings, metrics)
    _say_who_may_call(settings.host, registry.now.keys)
    _reload_on_sighup(registry)
    if settings.watch:
        _watch(registry, settings)
    application = Application(settings, registry, metrics)  # both transports share it
    gc.freeze()  # start-up objects out of every later collection (Application.collect_after)
    grpc_server = None
    if settings.grpc:
        grpc_server = create_server(settings, application,
                                    f"{settings.host}:{settings.grpc_port}")

    def drain() -> None:
        application.lifecycle.draining = True
        if grpc_server is not None:
            grpc_server.enter_graceful_shutdown()

    # uvicorn re-raises the signal it shut down on once its handlers are restored; with the
    # default handlers that would kill the process before gRPC has drained, so hold these.
    held = {sig: signal.signal(sig, lambda *_: None) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        if settings.rest:
            app = create_app(settings, application)
            config = uvicorn.Config(app, host=settings.host, port=settings.port,
                                    log_level="info", log_config=None,
                                    access_log=False)  # reloc.access writes one line each
            _Uvicorn(config, drain).run()  # returns after a graceful shutdown
        else:
            _wait_for_signal()
            drain()
    finally:
        if grpc_server is not None:
            stop_server(grpc_server)
        for sig, handler in held.items():
            signal.signal(sig, handler)


def _reload_on_sighup(registry: Registry) -> None:
    """``kill -HUP`` reloads maps, models and keys.

    One reload thread, started once: the signal handler only sets an event and returns, so
    a burst of HUPs runs one reload, then one more if any came in meanwhile (never a thread
    per signal).
    """
    wanted = threading.Event()

    def loop() -> None:
        while True:
            wanted.wait()
            wanted.clear()
            registry.reload()

    threading.Thread(target=loop, name="reload", daemon=True).start()
    signal.signal(signal.SIGHUP, lambda *_: wanted.set())


def _watch(registry: Registry, settings: Settings, period_s: float = 1.0) -> None:
    """``--watch``: reload whenever a file of the scenes folder or the keys file changes.

    Polled every ``period_s``; a change is taken once it has stood still for a period.
    """
    def snapshot() -> dict[str, tuple[int, int]]:
        paths = list(settings.scenes_dir.glob("*.json"))
        if settings.api_keys_file is not None:
            paths.append(settings.api_keys_file)
        for scene in registry.now.localizer.scenes.values():
            paths.extend(scene.models.values())
        out = {}
        for p in paths:
            try:
                st = p.stat()
            except OSError:
                continue
            out[str(p)] = (st.st_size, st.st_mtime_ns)
        return out

    def loop() -> None:
        seen = snapshot()
        while True:
            time.sleep(period_s)
            now = snapshot()
            if now != seen:
                time.sleep(period_s)  # let a writer finish
                if snapshot() == now:
                    registry.reload()
                    seen = snapshot()

    threading.Thread(target=loop, name="watch", daemon=True).start()


def _say_who_may_call(host: str, keys: Keys) -> None:
    """Log whether keys are required (key names only).

    An open service that listens beyond loopback says so with a warning.
    """
    if keys.enabled:
        log.info("API keys required: %d keys (%s)", len(keys.keys),
                 ", ".join(k.name for k in keys.keys))
    elif not ipaddress.ip_address(_resolve(host)).is_loopback:
        log.warning("no API keys (--api-keys): anyone who reaches %s may localize against "
                    "every scene", host)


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
