"""One settled sensor capture at a given drive, as the ring's forward and backward waves.

Every procedure that reads the vibration sensors goes through :func:`capture_waves`: set the
drive, let the ring settle (device-timed), capture N drive periods, and convert the three
sensors' complex amplitudes to physical modal coordinates (Eq. 26, rescaled to metres as in
docs/waves.md) and to A_f, A_b. Three sensors see only k mod 3, so neighbouring wavenumbers alias
onto the working wave; what comes out is what the sensors can tell, no more.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from labctl.core.waves import physical_modal_from_sensors, wave_amplitudes

if TYPE_CHECKING:  # pragma: no cover
    from drivers import Bench
    from labctl.core.sink import Columns

#: Longest capture a calibration measurement may use (the issue's definition of "a capture").
MAX_PERIODS = 64


@dataclass(frozen=True)
class WaveCapture:
    """What one capture says about the ring (physical metres, docs/waves.md phasors)."""

    x: np.ndarray  # complex amplitude per sensor, m
    C: complex
    S: complex
    eta0: complex
    A_f: complex
    A_b: complex
    t_s: float  # device clock at the end of the capture, s
    #: complex standard deviation (m) of A_f or A_b of this capture, from the scatter of its
    #: windows (NaN for a single-window capture) and the real degrees of freedom behind it
    sigma: float = math.nan
    dof: int = 0

    @property
    def twr(self) -> float:
        fa, fb = abs(self.A_f), abs(self.A_b)
        return min(fa, fb) / max(fa, fb) if max(fa, fb) > 0 else math.nan

    @property
    def swr_inv(self) -> float:
        fa, fb = abs(self.A_f), abs(self.A_b)
        return (fa - fb) / (fa + fb) if fa + fb > 0 else math.nan

    @property
    def rms(self) -> float:
        return math.hypot(abs(self.A_f), abs(self.A_b))


def energise(bench: Bench) -> None:
    """Amplifiers on and outputs on at zero drive (amplitudes then ramp by the slew limit)."""
    n = bench.fpga.n_channels
    bench.fpga.set_drive(np.zeros(n), np.zeros(n))
    bench.amplifiers.enable()
    bench.fpga.output_enable(True)


def capture_waves(bench: Bench, k: int, amplitudes: Any, phases: Any, *, settle_s: float,
                  n_periods: int = MAX_PERIODS, windows: int = 1) -> WaveCapture:
    """Drive, settle, capture; return the waves.

    Parameters
    ----------
    bench : Bench
        An open bench with outputs on (see :func:`energise`).
    k : int
        Working wavenumber (for T).
    amplitudes, phases : sequences of float
        Per channel: fraction of full scale, rad (channel r outputs a_r cos(w t - phi_r)).
    settle_s : float
        Device time to wait after the drive change before integrating (>= 5 modal time
        constants so the ring's envelope has settled to < e^-5 = 0.7 %).
    n_periods : int
        Drive periods integrated (at most :data:`MAX_PERIODS`).
    windows : int
        Windows the periods are split into for the capture's own noise estimate
        (:func:`capture_current`).
    """
    bench.fpga.set_drive(np.asarray(amplitudes, float), np.asarray(phases, float))
    return capture_current(bench, k, settle_s=settle_s, n_periods=n_periods, windows=windows)


def capture_current(bench: Bench, k: int, *, settle_s: float,
                    n_periods: int = MAX_PERIODS, windows: int = 1) -> WaveCapture:
    """Capture the waves at whatever the bench drives now (direct or control-path mode).

    The wait for the ring to settle is device-timed, in the same command: the FPGA integrates
    consecutive windows and only the last ``n_periods`` drive periods, which start at least
    ``settle_s`` after the command, are kept. The host never sleeps to time the ring.

    Parameters
    ----------
    windows : int
        Split the kept ``n_periods`` into this many equal windows (``n_periods`` must divide
        by it): their mean is the capture (the same integral as one window), their scatter
        gives the capture's own noise, ``sigma`` (m, complex standard deviation of A_f or
        A_b of the mean) with ``4 (windows - 1)`` real degrees of freedom. White sensor noise
        maps through T with equal, uncorrelated parts on A_f and A_b, so both are pooled.
    """
    if windows < 1 or n_periods % windows:
        raise ValueError(f"{n_periods} periods do not split into {windows} windows")
    sub = n_periods // windows
    window_s = sub / float(bench.fpga.frequency_hz)
    wait_windows = math.ceil(settle_s / window_s) if settle_s > 0 else 0
    cap = bench.fpga.capture_sensors(int(sub), wait_windows + windows)
    bench.check()
    xs = np.asarray(cap.x[-windows:], complex)
    x = xs.mean(axis=0)
    C, S, eta0 = physical_modal_from_sensors(x, k)
    A_f, A_b = wave_amplitudes(C, S)
    sigma, dof = math.nan, 0
    if windows > 1:
        per = [wave_amplitudes(*physical_modal_from_sensors(row, k)[:2]) for row in xs]
        af = np.array([p[0] for p in per], complex)
        ab = np.array([p[1] for p in per], complex)
        ss = float(np.sum(np.abs(af - af.mean()) ** 2) + np.sum(np.abs(ab - ab.mean()) ** 2))
        sigma = math.sqrt(ss / (2 * (windows - 1)) / windows)  # of the mean of the windows
        dof = 4 * (windows - 1)
    return WaveCapture(x=x, C=complex(C), S=complex(S), eta0=complex(eta0), A_f=complex(A_f),
                       A_b=complex(A_b), t_s=float(cap.t_end_s), sigma=sigma, dof=dof)


CAPTURE_COLUMNS: Columns = {
    "x": ("m", "complex128", (3,)),
    "A_f": ("m", "complex128"),
    "A_b": ("m", "complex128"),
    "twr": "1",
    "swr_inv": "1",
    "t": "s",
}


def capture_row(cap: WaveCapture) -> dict[str, Any]:
    """The stream columns of :data:`CAPTURE_COLUMNS` for one capture."""
    return {"x": cap.x, "A_f": cap.A_f, "A_b": cap.A_b, "twr": cap.twr,
            "swr_inv": cap.swr_inv, "t": cap.t_s}
