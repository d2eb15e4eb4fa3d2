"""End-to-end latency of the firmware pipeline, by stage, in sim time (µs recorded, ms reported).

A stage is ``<sensor>_to_<point>``: the time from a sample's own timestamp (``t_us``, the
sensor's time where the wire carries one, else the driver's stamp, as the firmware sees it) to a
point in the pipeline:

    link     the message arrived at the receiver (the link's arrival time; no host time; only for
             messages that carry their own sample time)
    driver   the driver handed it to the estimator task (emulated clock at the poll)
    fused    its fusion changed the published state (emulated clock in the estimator task)
    attitude the first ATTITUDE message carrying that effect was sent (emulated clock)

``imu_to_attitude`` is, for each ATTITUDE message, its send time minus the sample time of the
newest IMU sample whose effect it carries. ``gnss_to_fused`` runs from the GNSS sample time to
the tick at which its fusion affected the published state: with a delayed fusion horizon that is
about the horizon's delay. Points after "link" use the scheduler's emulated target clock
(tick time + K × host time in the frame), so they include the simulated compute time.
"""

from __future__ import annotations

from array import array

import numpy as np

SENSORS = ("imu", "gnss", "mag", "baro")
POINTS = ("link", "driver", "fused", "attitude")
STAGES = tuple(f"{s}_to_{p}" for s in SENSORS for p in POINTS)


class LatencyProbe:
    """Records per-stage latencies (integer µs) into growable int64 arrays; never allocates per event."""

    def __init__(self):
        self.samples = {s: array("q") for s in STAGES}
        self.delivered_t_us = {s: array("q") for s in SENSORS}   # sample time of every delivered message
        self.fused_t_us = {s: array("q") for s in SENSORS}       # sample time of every fusion event
        # per sensor: (delivered times, _to_link, _to_driver) arrays, looked up once per message
        self._delivery = {s: (self.delivered_t_us[s], self.samples[f"{s}_to_link"], self.samples[f"{s}_to_driver"])
                          for s in SENSORS}

    def delivery_arrays(self, sensor: str) -> tuple[array, array, array]:
        """(sample times, ``_to_link``, ``_to_driver``) of one sensor, for a caller that inlines ``delivered``."""
        return self._delivery[sensor]

    def record(self, stage: str, dt_us: float) -> None:
        self.samples[stage].append(int(round(dt_us)))

    def delivered(self, sensor: str, m, t_arrival_us: int, t_driver_us: float) -> None:
        """A message ``m`` (with ``t_us``, ``stamped``) handed over by its driver.

        A message whose wire format carries no time was stamped by the driver from its reception
        time, so its ``_to_link`` stage would measure the stamping rule, not the link: left out.
        """
        sent, to_link, to_driver = self._delivery[sensor]
        t = m.t_us
        sent.append(t)
        if m.stamped:
            to_link.append(t_arrival_us - t)
        to_driver.append(int(t_driver_us - t))

    def report_ms(self) -> dict:
        """{stage: {p50, p99, max, count}} in ms; stages without samples are left out."""
        out = {}
        for s, a in self.samples.items():
            if not len(a):
                continue
            d = np.frombuffer(a, dtype=np.int64) * 1e-3
            out[s] = {"p50": float(np.percentile(d, 50)), "p99": float(np.percentile(d, 99)),
                      "max": float(d.max()), "count": int(d.size)}
        return out


class FusionWatch:
    """Turns the filter's fusion-status counters into ``<sensor>_to_fused`` and ``_to_attitude`` events.

    Called once per estimator tick (after the IMU sample went in): a rise in a kind's ``n_fused``
    means that kind's newest sample (``t_fused_us``, its sample time) now affects the published
    state. The next ATTITUDE message then closes its ``_to_attitude`` stage.
    """

    # status kinds → latency sensor names (gnss_vel is fused with gnss_pos at the same sample time)
    KINDS = {"gnss_pos": "gnss", "mag": "mag", "heading": "mag", "baro": "baro"}

    def __init__(self, status: np.ndarray, kinds: tuple[str, ...], probe: LatencyProbe):
        self.probe = probe
        # per watched kind: its status row, its sensor, and that sensor's stage arrays (bound once: this runs
        # after every fusion, and an f-string + dict lookup per event was most of it)
        self._rows = [(kinds.index(k), s, probe.samples[f"{s}_to_fused"], probe.fused_t_us[s])
                      for k, s in self.KINDS.items() if k in kinds]
        self._to_attitude = {s: probe.samples[f"{s}_to_attitude"] for s in SENSORS}
        self._imu_to_attitude = probe.samples["imu_to_attitude"]
        # field views into the live status array: cheap to index every tick
        self._n_fused = status["n_fused"]
        self._t_fused = status["t_fused_us"]
        self._seen = [0] * len(self._rows)
        self._pending: list[tuple[str, int]] = []

    def after_estimator(self, t_now_us: float) -> None:
        n_fused = self._n_fused.tolist()
        seen = self._seen
        for j, (row, sensor, to_fused, fused_t) in enumerate(self._rows):
            n = n_fused[row]
            if n != seen[j]:
                seen[j] = n
                t_s = int(self._t_fused[row])
                to_fused.append(int(round(t_now_us - t_s)))      # LatencyProbe.record, inlined
                fused_t.append(t_s)
                self._pending.append((sensor, t_s))

    def after_attitude(self, t_send_us: float, t_imu_us: int) -> None:
        self._imu_to_attitude.append(int(round(t_send_us - t_imu_us)))
        if self._pending:
            to_attitude = self._to_attitude
            for sensor, t_s in self._pending:
                to_attitude[sensor].append(int(round(t_send_us - t_s)))
            self._pending.clear()
