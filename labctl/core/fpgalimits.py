"""The FPGA's documented limits (docs/protocol.md) that a bench file's values must respect.

The values of ``[controller]`` go to the FPGA's ``configure_loop`` as they are, and the drive
frequency is swept around ``stator.nominal_freq_Hz`` with ``set_frequency``: a bench file
outside these ranges would be refused by the FPGA in the middle of a run, so the bench file's
validator (:mod:`labctl.core.config`) refuses it first. Standard library only.
"""

from __future__ import annotations

#: ``set_frequency`` ``freq_hz``: drive frequency range, Hz.
DRIVE_FREQ_HZ = (1000.0, 100000.0)
#: ``configure_loop`` ``rate_hz``: sample / loop rate range, Hz.
LOOP_RATE_HZ = (10.0, 20000.0)
#: ``configure_loop`` ``kp``, ``ki``, ``kd``: largest gain (1/rad, 1/(rad s), s/rad).
LOOP_GAIN_MAX = 1e6
#: ``configure_loop`` ``d_filter_hz``: derivative low-pass corner range, Hz (and below
#: ``rate_hz / 2``).
D_FILTER_HZ = (0.01, 10000.0)
