"""ARX(9) recovers a known ARX system exactly; the hold baseline holds the last measurement."""

from __future__ import annotations

import numpy as np
import pytest

from core.errors import EstimationError, IdentificationError
from core.estimation import ArxConfig, fit_arx, hold_last_ahead, hold_last_prediction


def stable_ar_coefficients(rng, order):
    """Coefficients of a stable AR polynomial from random roots inside the unit circle."""
    roots = []
    while len(roots) < order:
        if order - len(roots) >= 2 and rng.random() < 0.5:
            z = 0.9 * rng.random() * np.exp(1j * np.pi * rng.random())
            roots += [z, np.conj(z)]
        else:
            roots.append(0.9 * (2 * rng.random() - 1))
    poly = np.real(np.poly(roots))  # 1, -a1, ..., -a_order
    return -poly[1:]


def simulate_arx(a, b, c, u, delay, noise, rng):
    N, d = u.shape[0], a.shape[0]
    na, nb = a.shape[1], b.shape[1]
    y = np.zeros((N, d))
    for k in range(N):
        for j in range(d):
            acc = c[j]
            for i in range(na):
                if k - 1 - i >= 0:
                    acc += a[j, i] * y[k - 1 - i, j]
            for i in range(nb):
                if k - delay - i >= 0:
                    acc += b[j, i] @ u[k - delay - i]
            y[k, j] = acc + noise * rng.standard_normal()
    return y


@pytest.fixture(scope="module")
def known_arx():
    rng = np.random.default_rng(40)
    d, order = 3, 9
    a = np.stack([stable_ar_coefficients(rng, order) for _ in range(d)])
    b = rng.standard_normal((d, order, 1))
    c = rng.standard_normal(d)
    u = rng.standard_normal((400, 1))  # persistently exciting
    y = simulate_arx(a, b, c, u, 1, 0.0, rng)
    return a, b, c, u, y


def test_arx9_recovers_known_system_exactly(known_arx):
    a, b, c, u, y = known_arx
    model = fit_arx(y, u, ArxConfig(order=9))
    np.testing.assert_allclose(model.a, a, atol=1e-8)
    np.testing.assert_allclose(model.b, b, atol=1e-8)
    np.testing.assert_allclose(model.c, c, atol=1e-8)
    assert np.all(model.rank == 9 + 9 + 1)
    pred = model.predict_one_step(y, u)
    np.testing.assert_allclose(pred[model.lag :], y[model.lag :], atol=1e-8)
    assert np.all(np.isnan(pred[: model.lag]))


def test_arx_k_step_prediction_follows_noise_free_system(known_arx):
    a, b, c, u, y = known_arx
    model = fit_arx(y, u)
    ahead = model.predict_ahead(y[:300], u[:300], u[300:320])
    np.testing.assert_allclose(ahead, y[300:320], atol=1e-6)


def test_arx_ignores_missing_frames(known_arx):
    a, b, c, u, y = known_arx
    y_gaps = y.copy()
    y_gaps[50:60] = np.nan
    model = fit_arx(y_gaps, u)
    np.testing.assert_allclose(model.a, a, atol=1e-8)
    pred = model.predict_one_step(y_gaps, u)
    # frames whose 9-frame history touches the gap have no one-step prediction
    assert np.all(np.isnan(pred[51:69])) and np.all(np.isfinite(pred[[50, 69]]))
    np.testing.assert_allclose(pred[69:], y[69:], atol=1e-8)


def test_arx_errors():
    with pytest.raises(IdentificationError, match="complete frames"):
        fit_arx(np.zeros((15, 1)), np.zeros(15))
    with pytest.raises(EstimationError, match="same N"):
        fit_arx(np.zeros((50, 2)), np.zeros(40))


def test_hold_last_measurement():
    y = np.array([[1.0, np.nan], [2.0, 5.0], [np.nan, np.nan], [4.0, 7.0]])
    pred = hold_last_prediction(y)
    expected = np.array([[np.nan, np.nan], [1.0, np.nan], [2.0, 5.0], [2.0, 5.0]])
    np.testing.assert_array_equal(pred, expected)
    lm = np.random.default_rng(41).standard_normal((6, 4, 3))
    np.testing.assert_array_equal(hold_last_prediction(lm)[1:], lm[:-1])
    np.testing.assert_array_equal(hold_last_ahead(lm[-1], 3), np.stack([lm[-1]] * 3))
