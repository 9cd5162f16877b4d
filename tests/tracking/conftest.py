"""A short synthetic recording shared by the tracking tests (made once per test run).

Five seconds of the standard scenario, with one marker attached at 3 s, so that the tests see
initialization, tracking, an occlusion and a marker joining on its own.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from core.data import Recording, load_recording
from core.data.synth import write_scenario
from core.data.synth.config import HeartConfig, ScenarioConfig

SHORT = ScenarioConfig(name="short", duration_s=5.0,
                       heart=HeartConfig(late_marker_attach_s=(3.0,)))


@pytest.fixture(scope="session")
def short_recording_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_scenario(tmp_path_factory.mktemp("short") / "rec", SHORT, seed=3)


@pytest.fixture
def short_recording(short_recording_dir: Path) -> Recording:
    rec = load_recording(short_recording_dir)
    yield rec
    rec.close()
