"""A ``sim.fpga_device.Device`` driven in process, request by request through the wire codec
(no port, no thread), and the drive the kernel tests start from."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from drivers import codec as C
from drivers.protocol import Message
from sim.fpga_device import Device

Request = Callable[..., Message]


def requester(d: Device) -> Request:
    """``req(cmd, ok=True, **fields)``: one request to ``d``, its reply decoded; with ``ok``
    (the default) the reply must be OK."""
    seq = [0]

    def req(cmd: str, ok: bool = True, **fields: Any) -> Message:
        seq[0] += 1
        reply = C.decode_reply(d.handle(C.encode_request(cmd, seq[0], **fields))[0])
        assert reply.ok or not ok, reply
        return reply

    return req


def drive_test_path(d: Device, freq_hz: float, **loop: Any) -> Request:
    """Outputs on at ``freq_hz``, driven at u = 0.5 of a 21-point test path (a fixed
    amplitude, phases turning with u), and with ``loop`` the position loop configured;
    returns the device's :func:`requester`."""
    req = requester(d)
    req("set_watchdog", timeout_s=600.0)
    req("set_frequency", freq_hz=freq_hz)
    req("amp_enable", enable=1)
    us = np.linspace(-1, 1, 21)
    pts = [(0.5, ph) for u in us for ph in (0.0, np.pi / 3 * u + np.pi, -np.pi / 3 * u + np.pi)]
    req("load_path", u_min=-1.0, u_max=1.0, n_points=21, n_channels=3, points=pts)
    req("set_u", u=0.5)
    req("output_enable", enable=1)
    if loop:
        req("configure_loop", **loop)
    return req
