"""The numbered examples run as a newcomer runs them, on the bundled sample (a few frames)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


def _run(name: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(EXAMPLES / name), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)


def _mm(text: str, label: str) -> float:
    found = re.search(rf"{label}:\s+([0-9.]+) mm", text)
    assert found, f"no {label!r} in:\n{text}"
    return float(found.group(1))


@pytest.mark.slow
def test_01_tracks_the_sample_and_bridges_the_occlusion() -> None:
    out = _run("01_track_a_recording.py", "--frames", "20", "--occlude", "85:95")
    assert out.returncode == 0, out.stderr[-2000:]
    text = out.stdout
    assert "standard: 360 frames at 30 fps, 3 cameras" in text
    frames = re.search(r"tracked frames (\d+)\.\.(\d+)", text)
    assert frames, text
    first, last = int(frames.group(1)), int(frames.group(2))
    assert last - first + 1 == 20 and first <= 85 and 95 <= last + 1
    assert "landmarks matched to true markers: 26 (0 false)" in text
    # the sample's figures are a few hundredths of a millimetre (README, Results)
    assert 0.0 < _mm(text, "estimate error") < 0.1
    assert 0.0 < _mm(text, "one-step prediction error") < 0.15
    assert 0.0 < _mm(text, "occlusion bridging error") < 0.2
    assert "mean over 10 occluded frames (85:95)" in text


def test_01_says_what_is_wrong_with_its_arguments(tmp_path: Path) -> None:
    out = _run("01_track_a_recording.py", str(tmp_path / "missing"))
    assert out.returncode == 2 and out.stderr.startswith("error: ")
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1
    out = _run("01_track_a_recording.py", "--frames", "0")
    assert out.returncode == 2 and "--frames must be a positive" in out.stderr


@pytest.mark.slow
def test_02_bridges_a_phantom_point_from_its_neighbours() -> None:
    out = _run("02_tracks_without_pressure.py", "--init", "0:300", "--withhold", "3@300:360")
    assert out.returncode == 0, out.stderr[-2000:]
    text = out.stdout
    assert "tracks.csv: 750 frames, points 0, 1, 2, 3" in text
    assert "initialized on frames 0..299" in text
    found = re.search(r"point 3 withheld on frames 300\.\.359: estimate error ([0-9.]+) mm "
                      r"mean; holding its last position: ([0-9.]+) mm", text)
    assert found, text
    bridged, held = float(found.group(1)), float(found.group(2))
    assert bridged < 0.25 and bridged < 0.2 * held
    assert 0.0 < _mm(text, "one-step prediction error") < 0.4


def test_02_says_what_is_wrong_with_its_arguments() -> None:
    out = _run("02_tracks_without_pressure.py", "--withhold", "9@600:700")
    assert out.returncode == 2 and out.stderr.startswith("error: ")
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1
    assert "point(s) 9" in out.stderr
