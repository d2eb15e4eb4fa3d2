"""The 1 kHz path's shortcuts (issue 13, speed) give exactly what the long way gives.

* a scheduler task with ``due`` runs only when its work is due, and its idle slots are counted;
* the telemetry task skipped on the ticks before ``next_due_us`` sends the same bytes as one ticked
  every millisecond;
* the DroneCAN link's quiet receives (nothing due on the bus) return what full receives return, with the
  same link, bus and per-kind statistics;
* ``restamp`` makes the record ``dataclasses.replace`` makes, for every message type;
* the sensor models' ``emit`` returns each message with its emit time.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from firmware_sim.drivers import restamp
from firmware_sim.scheduler import Scheduler
from firmware_sim.telemetry import TelemetryTask
from links.dronecan_link import DroneCanLink
from links.mavlink_out import MavlinkOut
from links.messages import BaroSample, GnssFix, ImuSample, MagSample


def test_task_with_due_runs_only_when_due_and_counts_idle_slots():
    s = Scheduler(1000)
    ran: list[int] = []
    due = [5000]

    def work(t):
        ran.append(t)
        due[0] = t + 3000                 # next work three ticks later

    s.add("every", 1000, lambda t: None)
    task = s.add("lazy", 1000, work, due=lambda: due[0])
    for t in range(0, 20_000, 1000):
        s.tick(t)
    assert ran == [5000, 8000, 11000, 14000, 17000]
    assert len(task.durations_ns) == 5 and task.idle == 15
    st = task.stats_us(1.0, 1000.0)
    assert st["runs"] == 5 and st["idle"] == 15
    # load over all 20 slots, not over the 5 runs
    assert st["load_pct"] == pytest.approx(sum(task.durations_ns) / 1000 / (20 * 1000) * 100)
    assert len(s.tasks[0].durations_ns) == 20


class _Est:
    """The estimator task's face to telemetry: aligned with a fixed snapshot (SNAP layout)."""

    aligned = True
    attitude_only = False
    t_imu_us = 0

    def __init__(self):
        self._snap = [1.0, 0.0, 0.0, 0.0, 10.0, 1.0, -0.5, 100.0, 50.0, -300.0,
                      0.01, 0.01, 0.02, 1.0, 1.0, 2.0, 0.001, -0.002, 0.003]
        status = np.zeros(6, [("test_ratio", "f8"), ("t_us", "i8")])
        status["t_us"] = -1
        self.filter = type("F", (), {"status": status})()

    def snapshot(self):
        return self._snap


def _tlog(tmp_path, name, skip: bool) -> bytes:
    path = tmp_path / f"{name}.tlog"
    est = _Est()
    mav = MavlinkOut(None, path)
    tele = TelemetryTask(est, mav, None, (47.4, 8.5, 500.0))
    for t in range(1000, 2_500_001, 1000):
        est.t_imu_us = t
        if skip and t < tele.next_due_us():
            continue
        tele.tick(t)
    mav.close()
    return path.read_bytes()


def test_telemetry_skipped_until_due_sends_the_same_bytes(tmp_path):
    every = _tlog(tmp_path, "every", skip=False)
    lazy = _tlog(tmp_path, "lazy", skip=True)
    assert len(every) > 10_000 and lazy == every


def _can_traffic(link: DroneCanLink, quiet: bool):
    """Mag + baro at 50 Hz and a fix at 5 Hz, sent a block ahead as the harness does; receives every 1 ms."""
    rng = np.random.default_rng(3)
    got = []
    for block in range(3):
        t0 = block * 1_000_000
        for t in range(t0, t0 + 1_000_000, 20_000):
            link.send(t, MagSample(t, rng.normal(size=3) * 0.3))
            link.send(t, BaroSample(t, 101_000.0 + rng.normal(), 15.0))
        for t in range(t0, t0 + 1_000_000, 200_000):
            link.send(t + 120_000, GnssFix(t, 47.4, 8.5, 500.0, rng.normal(size=3), 3, 12, 1.0, 2.0, 0.3))
        for t in range(t0 + 1000, t0 + 1_000_001, 1000):
            if not quiet:
                link._quiet_until = 0            # force the full path: bus advance, heaps, NodeStatus
            msgs = link.receive(t)
            got.append((t, [dataclasses.astuple(m) for m in msgs], list(link.last_arrival_us)))
    return got


def _plain(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def test_dronecan_quiet_receives_equal_full_receives():
    a, b = DroneCanLink(), DroneCanLink()
    quiet, full = _can_traffic(a, True), _can_traffic(b, False)
    assert sum(len(m) for _, m, _ in quiet) > 300
    assert _plain(quiet) == _plain(full)
    sa, sb = a.summary(), b.summary()
    assert sa == sb
    assert sa["bus"]["load_percent"] > 0 and a.nodes.keys() == b.nodes.keys()


def test_bus_next_event_bounds_the_work():
    link = DroneCanLink()
    link.send(20_000, MagSample(20_000, np.array([0.2, 0.0, 0.4])))
    bus = link.bus
    assert bus.next_event_us() == 20_000          # the transfer is ready then
    assert bus.advance(19_000) == [] and bus.next_event_us() == 20_000
    assert link.receive(21_000)                   # arbitration at 20 ms, frame over, delivered
    assert bus.next_event_us() > 21_000


@pytest.mark.parametrize("msg", [
    ImuSample(5, np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.0, -9.8]), False),
    MagSample(5, np.array([0.2, 0.0, 0.4]), False),
    BaroSample(5, 101_325.0, 15.0, False),
    GnssFix(5, 47.0, 8.0, 500.0, np.zeros(3), 3, 10, 1.0, 2.0, 0.3, False),
])
def test_restamp_makes_what_dataclasses_replace_makes(msg):
    a, b = restamp(msg, 1234.0), dataclasses.replace(msg, t_us=1234)
    assert type(a) is type(b) and a is not msg and msg.t_us == 5
    assert _plain(dataclasses.astuple(a)) == _plain(dataclasses.astuple(b))
    assert type(a.t_us) is int


def test_sensor_emit_returns_each_message_with_its_emit_time():
    """``emit(tb)`` gives (emit times, messages), one time per message, inside the block, in order; a
    message leaves at its true sample time (GNSS: before the receiver's latency, which the harness adds)."""
    from hil.sensors import SensorSuite, load_profile
    from tests.test_sensors import HOME, M_NED, make_truth

    tb = make_truth(2.0)
    suite = SensorSuite.from_profile(load_profile("default"), 1, HOME, M_NED)
    for name in ("imu", "mag", "baro", "gnss"):
        emit_us, msgs = getattr(suite, name).emit(tb)
        assert emit_us.dtype == np.int64 and len(emit_us) == len(msgs) > 0, name
        assert np.all(np.diff(emit_us) > 0) and tb.t_us[0] <= emit_us[0] and emit_us[-1] <= tb.t_us[-1], name
        assert np.isin(emit_us, tb.t_us).all(), name                   # emitted on a truth tick
        assert [m.t_us for m in msgs] == emit_us.tolist(), name        # no fault: the stamp is the sample time
