from __future__ import annotations

from pathlib import Path

import pytest

from tests.app.synthetic import write_recording


@pytest.fixture(scope="session")
def small_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 20-frame, three-camera 320x240 recording with ground truth."""
    return write_recording(tmp_path_factory.mktemp("rec") / "small", frames=20)
