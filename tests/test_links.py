"""Noisy links: long reads in chunks that follow the line, lost ACKs of long operations
recovered from ``status``, byte errors in both directions (the emulator's
``corrupt_rate`` and ``corrupt_request_rate``). The CLI runs (sweep, step-test at 1e-3 per
byte both ways) are measured by benchmarks/links_bench.py.
"""

from __future__ import annotations

import numpy as np
import pytest

import drivers.protocol as P
from drivers import SerialBench
from labctl.core.config import BUILTIN_BENCH, load_bench_file
from sim.emulator import start_emulator

LOADED = load_bench_file(BUILTIN_BENCH)


@pytest.fixture
def bench(tmp_path):
    with start_emulator(LOADED.emulator, LOADED.config.stator, port="tcp") as h, \
            SerialBench(LOADED.config, fpga_url=h.url, lock_dir=tmp_path,
                        handle_signals=False) as b:
        b.amplifiers.enable()
        b.fpga.frequency_hz = 28000.0
        b.fpga.output_enable(True)
        b.fpga.set_drive([0.5, 0.4, 0.3], [0.0, 2.0, 4.0])
        b.fpga.transport.timeout = 0.2     # a lost request costs a timeout: keep it short
        yield h, b


def test_long_reads_shrink_on_a_noisy_line_and_stay_whole_on_a_clean_one(bench) -> None:
    h, b = bench
    full = P.max_records("read_encoder_log")
    t = b.fpga.transport
    reads0 = t.stats["tx_frames"]
    b.fpga.capture_encoder(1000.0, 2 * full / 1000.0)       # 2 full chunks
    assert b.fpga._read_chunk["read_encoder_log"] == full
    assert t.stats["failed_exchanges"] == 0 and t.stats["tx_frames"] - reads0 < 40
    # replies hit (what long frames suffer); lost requests only cost timeouts (below)
    h.faults.corrupt_rate = 1e-3
    t_ns, counts = b.fpga.capture_encoder(1000.0, 6.0)       # 72 kB of log
    assert len(t_ns) == len(counts) == 6000
    chunk = b.fpga._read_chunk["read_encoder_log"]
    assert chunk < full / 4                                   # a 65 kB frame never arrives
    assert t.stats["bad_frames"] > 0
    op_id = b.fpga.status().op_id
    h.faults.clear()
    # the same log read again on the clean line: no record differs
    again = b.fpga._read_all("read_encoder_log", op_id, 6000, "records")
    rec = np.concatenate(again)
    np.testing.assert_array_equal(rec["t_ns"], t_ns)
    np.testing.assert_array_equal(rec["counts"], counts)
    assert b.fpga._read_chunk["read_encoder_log"] > chunk      # growing back


def test_a_lost_ack_is_recovered_from_the_operation_id(bench) -> None:
    h, b = bench
    t = b.fpga.transport
    ops = h.device.stats["ops"]
    h.faults.drop_replies(1)                 # the ACK of the next request (the capture)
    cap = b.fpga.capture_sensors(280, repeats=3)
    assert cap.x.shape == (3, 3) and t.stats["acks_recovered"] == 1
    assert h.device.stats["ops"] == ops + 1  # started once, not twice


def test_a_lost_long_request_is_sent_again_once(bench) -> None:
    h, b = bench
    t = b.fpga.transport
    ops = h.device.stats["ops"]
    h.faults.drop_requests(1)                # the request never reaches the device
    t_ns, _ = b.fpga.capture_encoder(1000.0, 0.5)
    assert len(t_ns) == 500 and t.stats["acks_recovered"] == 0
    assert h.device.stats["ops"] == ops + 1 and "request dropped" in h.log


def test_a_noisy_reply_gets_more_attempts_than_a_silent_one(bench) -> None:
    h, b = bench
    t = b.fpga.transport
    h.faults.corrupt_rate = 0.006            # ~36 % of 75-byte status frames hit
    try:
        # 3 attempts each would lose one of 40 requests with probability 85 %; 9: 0.4 %
        for _ in range(40):
            b.fpga.status()
    finally:
        h.faults.clear()
    assert t.stats["bad_frames"] >= 5


def test_requests_are_corrupted_too(tmp_path) -> None:
    from drivers.transport import Transport

    with start_emulator(LOADED.emulator, LOADED.config.stator, port="tcp") as h, \
            Transport(h.url, timeout=0.1, retries=8, lock_dir=tmp_path) as t:
        h.faults.corrupt_request_rate = 0.01     # ~26 % of 30-byte requests hit
        for _ in range(30):                      # P(no request hit) ~ 1e-4
            assert t.request("status").ok
        assert h.bad_frames > 0 and t.stats["failed_exchanges"] >= h.bad_frames


def test_a_lost_request_does_not_starve_the_watchdog(tmp_path) -> None:
    """While the host waits out a request the device never got, its keep-alive frames
    still reach the device: a 0.4 s watchdog survives a 1 s timeout."""
    from drivers.transport import Transport

    with start_emulator(LOADED.emulator, LOADED.config.stator, port="tcp") as h, \
            Transport(h.url, timeout=1.0, lock_dir=tmp_path) as t:
        t.request("set_watchdog", timeout_s=0.4)
        t.request("amp_enable", enable=True)
        t.request("set_frequency", freq_hz=28000.0)
        t.request("output_enable", enable=True)
        h.faults.drop_requests(1)
        assert t.request("get_position").ok and t.stats["pings"] >= 5
        st = t.request("status")
        assert st["outputs_enabled"] and not st["watchdog_tripped"]
