"""Shared small models for the model tests (built once per session)."""

from __future__ import annotations

import numpy as np
import pytest

from core.model.params import MaterialParams
from core.model.state_space import HeartModel
from core.model.validation import LameCase, cap_landmarks

TRUE_PARAMS = MaterialParams(E_kpa=12.0, nu=0.4, eta2=0.05, beta=0.3)


@pytest.fixture(scope="session")
def cap_points() -> np.ndarray:
    """26 landmarks on a 25-degree cap of a 50 mm sphere (mm)."""
    return cap_landmarks(LameCase(), 26)


@pytest.fixture(scope="session")
def paper_model(cap_points: np.ndarray) -> HeartModel:
    """The paper's layout (52 nodes, 312 states), weak form, at TRUE_PARAMS."""
    return HeartModel.build(cap_points, normal_hint=np.array([0.0, 0.0, 1.0]),
                            layout="paper", params=TRUE_PARAMS)


@pytest.fixture(scope="session")
def heartbeat_pressure() -> np.ndarray:
    """Two heartbeats at 30 fps, kPa."""
    t = np.arange(60) / 30.0
    return 1.0 + 0.8 * np.sin(2 * np.pi * 1.2 * t) + 0.3 * np.sin(2 * np.pi * 2.4 * t + 0.5)
