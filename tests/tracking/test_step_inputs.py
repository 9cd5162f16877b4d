"""The pressure a step is driven by (core/tracking/system.py: step_inputs)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.signal import cont2discrete

from core.model.collocation import ReducedMatrices
from core.model.state_space import discretize, simulate_states
from core.tracking.config import TrackingConfig
from core.tracking.system import step_inputs


def test_mean_and_end_holds() -> None:
    p = np.array([1.0, 3.0, 2.0, 2.0, 6.0])
    np.testing.assert_array_equal(step_inputs(p, "end"), p)
    np.testing.assert_array_equal(step_inputs(p, "mean"), [1.0, 2.0, 2.5, 2.0, 4.0])
    np.testing.assert_array_equal(step_inputs(p[:1], "mean"), p[:1])
    with pytest.raises(ValueError, match="hold"):
        step_inputs(p, "middle")
    with pytest.raises(ValueError, match="pressure_hold"):
        TrackingConfig(pressure_hold="start")  # type: ignore[arg-type]


def _wall(fps: float, f0_hz: float, zeta: float) -> tuple[np.ndarray, np.ndarray]:
    """A second-order wall ``q'' + 2 zeta w q' + w^2 q = w^2 p`` driven by a beat-like
    pressure on a 1 ms grid, both sampled at ``fps``: (pressure, wall) per frame."""
    dt = 1e-3
    t = np.arange(int(6.0 / dt)) * dt
    p = 3.0 * np.sin(2 * np.pi * 1.2 * t) ** 4 + 0.5 * np.sin(2 * np.pi * 2.4 * t + 0.4)
    w = 2 * np.pi * f0_hz
    Ad, Bd, *_ = cont2discrete((np.array([[0.0, 1.0], [-w * w, -2 * zeta * w]]),
                                np.array([[0.0], [w * w]]), np.array([[1.0, 0.0]]),
                                np.zeros((1, 1))), dt)
    x = np.zeros(2)
    q = np.empty(t.size)
    for k in range(t.size):
        x = Ad @ x + Bd[:, 0] * p[k]
        q[k] = x[0]
    step = int(round(1.0 / (fps * dt)))
    return p[::step], q[::step]


def _fitted(p: np.ndarray, q: np.ndarray, fps: float, hold: str, f0_hz: float,
            zeta: float) -> tuple[float, float]:
    """Identify an implicit-Euler oscillator (frequency, damping, gain) on the frames after
    the first second: (RMS error, identified frequency in Hz)."""
    dt = 1.0 / fps
    u = step_inputs(p, hold)

    def sim(th: np.ndarray) -> np.ndarray:
        w, z, g = th
        red = ReducedMatrices(np.eye(1), np.eye(1) * 2 * z * w, np.eye(1) * w * w,
                              np.array([g * w * w]), np.zeros(1))
        A, B = discretize(red, dt)
        x = simulate_states(A, B, lambda pk: np.array([0.0, g * pk]), u,
                            x0=np.array([0.0, g * u[0]]))
        return x[:, 1]

    k0 = int(fps)
    r = least_squares(lambda th: (sim(th) - q)[k0:], x0=[2 * np.pi * f0_hz, zeta, 1.0],
                      bounds=([1.0, 0.01, 0.1], [500.0, 5.0, 10.0]))
    return float(np.sqrt(np.mean(r.fun**2))), float(r.x[0] / (2 * np.pi))


@pytest.mark.parametrize(("fps", "f0_hz", "zeta"), [(30.0, 6.0, 0.4), (90.0, 4.0, 0.7)])
def test_the_mean_hold_fits_a_continuously_driven_wall_better(fps: float, f0_hz: float,
                                                              zeta: float) -> None:
    """Identified from the data, the implicit-Euler model fits a wall that follows the
    pressure continuously about twice as well with the mean hold, and finds its frequency."""
    p, q = _wall(fps, f0_hz, zeta)
    rms_end, f_end = _fitted(p, q, fps, "end", f0_hz, zeta)
    rms_mean, f_mean = _fitted(p, q, fps, "mean", f0_hz, zeta)
    assert rms_mean < 0.65 * rms_end
    assert abs(f_mean - f0_hz) < min(0.05 * f0_hz, abs(f_end - f0_hz))
