"""Make the synthetic-image utilities of this folder importable as ``tests.vision.synthetic``
(the suite runs in importlib mode, which does not put the repository root on the path)."""

from __future__ import annotations

import sys
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parents[2])
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)
