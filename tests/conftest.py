"""Shared fixtures: a random generator seeded by the test's node id (PoseLib's test_rng idea)."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest


@pytest.fixture
def rng(request: pytest.FixtureRequest) -> np.random.Generator:
    """A generator whose seed depends only on the test's node id, so failures reproduce."""
    digest = hashlib.sha256(request.node.nodeid.encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))
