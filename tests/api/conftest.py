"""The session-wide live servers of the tests that talk to the service as an outside client.

The :func:`live` pair (REST and gRPC over the shared localizer, ``tests/fixtures/api.py``)
serves the generated clients, reflection clients, schemathesis and the browser on real
sockets.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from tests.fixtures.api import SETTINGS, Live, running, shared_localizer


@pytest.fixture(scope="session")
def live() -> Iterator[Live]:
    with running(SETTINGS, shared_localizer()) as servers:
        yield servers
