"""Shared fixtures: a random generator seeded by the test's node id (PoseLib's test_rng idea)."""

from __future__ import annotations

import hashlib
import os

import numpy as np
import pytest
from hypothesis import settings

# Deadlines are meaningless on a shared, noisy machine. CI runs derandomized so that a given
# commit always tests the same examples; local runs keep exploring new ones.
settings.register_profile("dev", deadline=None)
settings.register_profile("ci", deadline=None, derandomize=True)
settings.load_profile("ci" if os.environ.get("CI") else "dev")


@pytest.fixture
def rng(request: pytest.FixtureRequest) -> np.random.Generator:
    """A generator whose seed depends only on the test's node id, so failures reproduce."""
    digest = hashlib.sha256(request.node.nodeid.encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def pytest_sessionstart(session: pytest.Session) -> None:
    """Compile the pose kernels once, before any test: numba's cache then serves every later
    process (the servers some tests start must not spend their readiness timeout compiling)."""
    from service.pose.estimate import warm_up

    warm_up()
