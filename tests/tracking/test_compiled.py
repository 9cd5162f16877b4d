"""The background warm-up compiles every kernel signature the tracker needs (else the app's
first initialization on a new machine would stall on compiling)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = """
import sys
from core.estimation import _compiled as E
from core.tracking.compilation import warm_up
from core.vision import geometry_kernels as G, kernels as K
warm_up(3)

def signatures():
    return {(m.__name__, n): set(map(str, getattr(m, n).signatures)) for m in (K, G, E)
            for n in dir(m) if hasattr(getattr(m, n), "signatures")}

before = signatures()
from core.data import load_recording
from core.tracking.config import TrackingConfig
from core.tracking.occlusion import FrameRange
from core.tracking.session import TrackingSession
rec = load_recording(sys.argv[1])
s = TrackingSession(rec, TrackingConfig())
s.start_initialization()
s.occlusions.add_camera(1, FrameRange(s.frame + 5, s.frame + 8))
for _ in range(40):
    s.step()
new = {k: v - before.get(k, set()) for k, v in signatures().items()}
print({f"{m}.{n}": sorted(v) for (m, n), v in new.items() if v})
"""


@pytest.mark.slow
def test_warm_up_compiles_what_tracking_uses(short_recording_dir: Path) -> None:
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(short_recording_dir)], cwd=ROOT,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "{}"
