"""Fixtures of the upload tests (tests/test_ingest_*.py, tests/test_upload_*.py), registered for the
whole suite by tests/conftest.py (pytest_plugins). A module's own fixture of the same name wins."""
from __future__ import annotations

import pytest

from tests.upload_helpers import Episode, LiveServer, Proxy, episode_files


@pytest.fixture
def server(tmp_path):
    """The ingest server on a loopback port, its store in tmp_path/store, serving TOKEN."""
    with LiveServer(tmp_path / "store") as s:
        yield s


@pytest.fixture
def ep(tmp_path) -> Episode:
    return episode_files(tmp_path / "rec" / "s1", "rig1-20260101T000000Z-001")


@pytest.fixture
def proxy(server):
    """A proxy in front of `server`, to drop, stall or damage the connection on cue."""
    p = Proxy(server.port)
    yield p
    p.close()
