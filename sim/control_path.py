"""The control path held in the emulated FPGA (``load_path``), and its modal forces.

The FPGA interpolates the loaded path linearly in u (docs/protocol.md ``load_path``). The
position loop evaluates it every tick, so :func:`path_forces` precomputes the ring's modal
forces on a grid :data:`FINE_PER_INTERVAL` times finer than the path's; the loop then
interpolates those forces instead of building the actuator inputs each tick.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

#: fine grid of the control path used inside the loop (interpolated modal forces)
FINE_PER_INTERVAL = 16


@dataclass
class LoadedPath:
    """A loaded control path: amplitude and phase per channel on a uniform grid of u."""

    u_min: float
    u_max: float
    amp: np.ndarray        # (n_points, n_channels)
    phase: np.ndarray      # (n_points, n_channels), rad
    crc: int

    @property
    def n_points(self) -> int:
        return self.amp.shape[0]

    def at(self, u: float) -> tuple[np.ndarray, np.ndarray]:
        """Amplitudes and phases at u (linear interpolation; the end points hold outside)."""
        n = self.n_points
        x = (min(max(u, self.u_min), self.u_max) - self.u_min) / (self.u_max - self.u_min)
        x *= n - 1
        j = min(int(x), n - 2)
        w = x - j
        return ((1 - w) * self.amp[j] + w * self.amp[j + 1],
                (1 - w) * self.phase[j] + w * self.phase[j + 1])


@dataclass(frozen=True)
class PathForces:
    """Modal forces (q1, q2, q0) of a path on a uniform fine grid of u.

    Plain lists: the loop reads them element by element, faster than from arrays.

    Attributes
    ----------
    q1, q2, q0 : list of complex
        Modal forces at the grid points.
    u_first : float
        u of the first grid point.
    inv_du : float
        1 / grid spacing in u.
    n : int
        Number of grid points.
    risky : bool
        Some grid point drives a channel over the amplifiers' current limit: the loop must
        then evaluate the currents every tick.
    """

    q1: list[complex]
    q2: list[complex]
    q0: list[complex]
    u_first: float
    inv_du: float
    n: int
    risky: bool


def path_forces(path: LoadedPath, mask: np.ndarray, force_matrix: np.ndarray,
                trips: Callable[[np.ndarray], bool]) -> PathForces:
    """The path's modal forces on the fine grid.

    Parameters
    ----------
    path : LoadedPath
        The loaded path.
    mask : ndarray, shape (n_channels,)
        1 for the channels whose force reaches the ring, else 0.
    force_matrix : ndarray
        The plant's actuator-to-modal-force matrix (first three rows: q1, q2, q0).
    trips : callable
        ``trips(amp)``: whether drive amplitudes ``amp`` put a channel over its current limit.
    """
    nf = (path.n_points - 1) * FINE_PER_INTERVAL + 1
    us = np.linspace(path.u_min, path.u_max, nf)
    x = np.linspace(0.0, path.n_points - 1, nf)
    j = np.minimum(x.astype(int), path.n_points - 2)
    w = (x - j)[:, None]
    amp = (1 - w) * path.amp[j] + w * path.amp[j + 1]
    ph = (1 - w) * path.phase[j] + w * path.phase[j + 1]
    inputs = mask[None, :] * amp * np.exp(-1j * ph)
    q = inputs @ force_matrix[:3].T
    risky = any(trips(a) for a in amp)
    return PathForces(q[:, 0].tolist(), q[:, 1].tolist(), q[:, 2].tolist(), float(us[0]),
                      (nf - 1) / (path.u_max - path.u_min), nf, risky)
