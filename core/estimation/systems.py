"""Synthetic linear systems and their simulation, for tests, benchmarks and examples.

Two families:

- :func:`random_stable_system`: a dense random non-normal A scaled to a given spectral
  radius, random B and landmark rows.
- :func:`quasi_static_system`: the structure of a discretized elastic surface patch, built
  the way a physical surface model is (but from a generic spring network, not from the heart
  model): nodes on a 40 mm x 40 mm patch, three displacement components per node, stiffness
  from a Gaussian-weighted spring network plus a stiffer border (Robin-like), lumped masses,
  Rayleigh damping, implicit Euler with the state ``[velocity; displacement]``. With the
  default constants the spectral radius of A is about 0.25 while ``||A||_2`` is about 0.9
  (strongly non-normal), and the response to the one scalar input (a pressure pushing every
  node along z) lives in a handful of dimensions. A landmark's rows are ``[0, Phi(x_j)]``
  with normalized Gaussian shape weights (a partition of unity).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from core.errors import EstimationError
from core.estimation._checks import FloatArray, as_covariance, as_float_array


@dataclass(frozen=True)
class LinearSystem:
    """A discrete linear system measured through landmarks.

    Attributes
    ----------
    A : (n, n) float64
        Transition matrix.
    B : (n, p) float64
        Input matrix.
    landmark_rows : (L, 3, n) float64
        Three rows of H (x, y, z in mm) per landmark.
    displacement_mask : (n,) bool
        States that are displacements (mm): where extra state noise goes.
    """

    A: FloatArray
    B: FloatArray
    landmark_rows: FloatArray
    displacement_mask: np.ndarray

    @property
    def n(self) -> int:
        """Number of states."""
        return self.A.shape[0]

    @property
    def H(self) -> FloatArray:
        """(3L, n) float64: all landmark rows stacked."""
        return self.landmark_rows.reshape(-1, self.n)

    def rows_by_id(self) -> dict[int, FloatArray]:
        """Landmark id (its index) -> its (3, n) rows, for :class:`KalmanFilter`."""
        return {j: self.landmark_rows[j] for j in range(self.landmark_rows.shape[0])}


def random_stable_system(
    n: int,
    n_landmarks: int,
    *,
    spectral_radius: float = 0.5,
    n_inputs: int = 1,
    seed: int = 0,
) -> LinearSystem:
    """A random dense, non-normal, stable system.

    Parameters
    ----------
    n : int
        Number of states.
    n_landmarks : int
        Number of landmarks (3 measurement rows each).
    spectral_radius : float
        Spectral radius of A, in (0, 1).
    n_inputs : int
        Number of inputs p.
    seed : int
        Random seed.
    """
    if not 0.0 < spectral_radius < 1.0:
        raise EstimationError(f"spectral_radius must lie in (0, 1), got {spectral_radius}")
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    A *= spectral_radius / np.max(np.abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((n, n_inputs))
    rows = rng.standard_normal((n_landmarks, 3, n)) / np.sqrt(n)
    return LinearSystem(A, B, rows, np.ones(n, dtype=bool))


def quasi_static_system(
    n_nodes: int = 60,
    n_landmarks: int = 26,
    *,
    stiffness: float = 30.0,
    mass_damping: float = 2.0,
    stiffness_damping: float = 0.08,
    seed: int = 0,
) -> LinearSystem:
    """A quasi-static surface-patch system with ``n = 6 * n_nodes`` states and one input.

    Parameters
    ----------
    n_nodes : int
        Nodes of the patch; the state has 3 velocities and 3 displacements per node.
    n_landmarks : int
        Landmarks at random positions inside the patch.
    stiffness : float
        Spring-network stiffness, in units of mass / step^2 (sets the spectral radius).
    mass_damping, stiffness_damping : float
        Rayleigh damping ``C = a M + b K``, in 1/step and step.
    seed : int
        Random seed (node and landmark positions, masses).
    """
    rng = np.random.default_rng(seed)
    nodes = rng.uniform(-20.0, 20.0, (n_nodes, 2))
    dist = np.linalg.norm(nodes[:, None] - nodes[None], axis=2)
    weights = np.exp(-((dist / 8.0) ** 2))
    np.fill_diagonal(weights, 0.0)
    border = np.linalg.norm(nodes, axis=1) > 15.0
    K_nodes = np.diag(weights.sum(axis=1)) - weights + np.diag(0.05 + 0.5 * border)
    m = 3 * n_nodes
    K = stiffness * np.kron(K_nodes, np.eye(3))
    M = np.kron(np.diag(rng.uniform(0.5, 1.5, n_nodes)), np.eye(3))
    C = mass_damping * M + stiffness_damping * K
    eye = np.eye(m)
    # implicit Euler: (M + C) v' + K c' = M v + F p ;  -v' + c' = c   (time step = 1)
    lhs = np.block([[M + C, K], [-eye, eye]])
    rhs = np.block([[M, np.zeros((m, m))], [np.zeros((m, m)), eye]])
    A = np.linalg.solve(lhs, rhs)
    force = np.zeros(m)
    force[2::3] = 1.0
    B = np.linalg.solve(lhs, np.concatenate([force, np.zeros(m)]))[:, None]
    landmarks = rng.uniform(-15.0, 15.0, (n_landmarks, 2))
    d_lm = np.linalg.norm(landmarks[:, None] - nodes[None], axis=2)
    phi = np.exp(-((d_lm / 6.0) ** 2))
    phi /= phi.sum(axis=1, keepdims=True)
    rows = np.zeros((n_landmarks, 3, 2 * m))
    for axis in range(3):
        rows[:, axis, m + axis :: 3] = phi
    mask = np.zeros(2 * m, dtype=bool)
    mask[m:] = True
    return LinearSystem(A, B, rows, mask)


def simulate(
    system: LinearSystem,
    inputs: ArrayLike,
    process_cov: ArrayLike | float,
    measurement_cov: ArrayLike | float,
    x0: ArrayLike,
    *,
    seed: int = 0,
) -> tuple[FloatArray, FloatArray]:
    """Simulate ``x_{k+1} = A x_k + B (u_k + w_k)``, ``y_k = H x_k + v_k``.

    Parameters
    ----------
    system : LinearSystem
        The system.
    inputs : (N, p) or (N,) float64
        Known inputs ``u_k``, k = 0 .. N-1.
    process_cov : float or (p, p) float64
        Input-noise covariance Cw (0 for none).
    measurement_cov : float or (3, 3) float64
        Per-landmark measurement-noise covariance (mm^2), 0 for none.
    x0 : (n,) float64
        Initial state.
    seed : int
        Random seed.

    Returns
    -------
    states : (N, n) float64
        ``x_0 .. x_{N-1}``.
    measurements : (N, L, 3) float64, mm
        ``y_k`` of every landmark.
    """
    u = np.asarray(inputs, dtype=np.float64)
    if u.ndim == 1:
        u = u[:, None]
    N, p = u.shape
    if p != system.B.shape[1]:
        raise EstimationError(f"inputs must have {system.B.shape[1]} columns, got {p}")
    rng = np.random.default_rng(seed)
    Cw = (
        np.zeros((p, p))
        if np.ndim(process_cov) == 0 and process_cov == 0
        else as_covariance(process_cov, "process_cov", p, semidefinite=True)
    )
    L_count = system.landmark_rows.shape[0]
    if np.ndim(measurement_cov) == 0 and measurement_cov == 0:
        Cv = np.zeros((3, 3))
    else:
        Cv = as_covariance(measurement_cov, "measurement_cov", 3)
    w = rng.multivariate_normal(np.zeros(p), Cw, size=N, method="eigh")
    v = rng.multivariate_normal(np.zeros(3), Cv, size=(N, L_count), method="eigh")
    x = as_float_array(x0, "x0", (system.n,)).copy()
    states = np.empty((N, system.n))
    for k in range(N):
        states[k] = x
        x = system.A @ x + system.B @ (u[k] + w[k])
    measurements = np.einsum("lin,kn->kli", system.landmark_rows, states) + v
    return states, measurements
