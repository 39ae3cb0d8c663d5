"""Live servers for the tests that talk to the service as an outside client would.

:func:`running` starts one REST server (uvicorn in a thread, a free loopback port) and one
gRPC server (port 0) over one localizer; the session-wide :func:`live` pair serves the
generated clients, reflection clients, schemathesis and the browser on real sockets.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import pytest
import uvicorn

from service.api.application import application_of
from service.api.grpc.server import create_server, stop_server
from service.api.metrics import Metrics
from service.api.rest.app import create_app
from service.api.serve import build_localizer
from service.api.settings import Settings
from service.pipeline.localizer import Localizer
from tests.api.test_rest import SETTINGS


@dataclass(frozen=True)
class Live:
    """Where the live servers listen, and what they share."""

    rest: str  # base URL, e.g. http://127.0.0.1:12345
    grpc: str  # target, e.g. 127.0.0.1:23456
    localizer: Localizer
    metrics: Metrics


@contextmanager
def running(settings: Settings, localizer: Localizer | None = None) -> Iterator[Live]:
    """REST and gRPC servers over one localizer and one metrics registry, stopped after."""
    localizer = localizer or build_localizer(settings)
    metrics = Metrics()
    application = application_of(settings, localizer, metrics)  # both transports share it
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rest = uvicorn.Server(uvicorn.Config(create_app(settings, application),
                                         host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=rest.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not rest.started and time.monotonic() < deadline:
        time.sleep(0.05)
    assert rest.started, "the REST server did not start"
    grpc_server = create_server(settings, application, "127.0.0.1:0")
    try:
        yield Live(f"http://127.0.0.1:{port}", f"127.0.0.1:{grpc_server.port}", localizer, metrics)
    finally:
        rest.should_exit = True
        thread.join(5)
        stop_server(grpc_server, grace_s=0.5)


@pytest.fixture(scope="session")
def live() -> Iterator[Live]:
    with running(SETTINGS) as servers:
        yield servers
