"""nmr_formation.cpu: how busy the machine's cores were over an interval (no ROS)."""
import os
import time

from nmr_formation import cpu


def test_busy_is_a_fraction_that_sees_this_process_work():
    meter = cpu.CpuMeter()
    end = time.monotonic() + 0.3
    while time.monotonic() < end:          # one core busy for 0.3 s
        pass
    busy = meter.busy()
    assert busy is not None and 0.0 <= busy <= 1.0
    assert busy >= 0.8 / os.cpu_count(), busy


def test_without_proc_stat_busy_is_none(monkeypatch):
    monkeypatch.setattr(cpu, 'cpu_times', lambda: None)
    assert cpu.CpuMeter().busy() is None
