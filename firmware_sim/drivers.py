"""Sensor drivers: read messages from their link ports and hand the estimator task samples in its units.

Drivers stamp each sample with the best sample time the link allows: the sensor's own time when
the message carries one, else reception time minus the link's nominal latency. Restamping makes a
new record (``restamp``): what the link delivered is never mutated.

``Driver`` polls one port (the IMU's, whose samples go to the filter as they are). ``SensorDriver``
polls the port that carries the other sensors and dispatches by message type, doing the conversions
a flight controller's drivers do:
- magnetometer: as is (body FRD, gauss);
- barometer: ISA pressure → altitude (m above mean sea level);
- GNSS: geodetic → tangent-plane NED about the configured origin with pymap3d (the same
  projection the simulator uses), at GNSS rate; a fix without 3-D lock is not passed on.
"""

from __future__ import annotations

import dataclasses
import math
import operator
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pymap3d

from links.messages import BaroSample, GnssFix, MagSample

T0_K = 288.15
P0_PA = 101325.0
LAPSE_KPM = 0.0065
EXP_INV = 0.19026323   # R·L/g0 for dry air (ISO 2533)


def altitude_from_pressure(p_pa: float) -> float:
    """ISA troposphere: h = T0/L · (1 − (p/p0)^(R L / g0)); NaN for a pressure that is not > 0 (a negative
    one would make a complex number, which no sensor check expects: found by tests/test_hostile_sim.py)."""
    if not p_pa > 0.0:
        return math.nan
    return T0_K / LAPSE_KPM * (1.0 - (p_pa / P0_PA) ** EXP_INV)


@dataclass(slots=True)
class GnssNed:
    t_us: int
    p_ned_m: np.ndarray
    v_ned_mps: np.ndarray
    h_acc_m: float
    v_acc_m: float
    s_acc_mps: float
    fix_type: int


def gnss_to_ned(fix, origin: tuple[float, float, float]) -> GnssNed | None:
    """A 3-D fix in tangent-plane NED about ``origin`` (None for no fix or a non-finite one)."""
    if fix.fix_type < 3:
        return None
    n, e, d = pymap3d.geodetic2ned(fix.lat_deg, fix.lon_deg, fix.alt_m, *origin)
    return GnssNed(fix.t_us, np.array([n, e, d]), np.asarray(fix.v_ned_mps, float),
                   fix.h_acc_m, fix.v_acc_m, fix.s_acc_mps, fix.fix_type)


_FIELDS_AFTER_T: dict[type, Callable] = {}     # message type → attrgetter of its fields after t_us


def restamp(m, t_us: int):
    """A copy of message ``m`` with sample time ``t_us`` (its ``stamped`` flag, the wire's, is kept).

    The same record ``dataclasses.replace(m, t_us=...)`` makes (every ``links.messages`` record starts with
    ``t_us`` and has at least two more fields), built from one attrgetter: ``replace`` looks up the fields
    on every call, a few µs on a path that runs for every magnetometer and baro sample.
    """
    cls = type(m)
    get = _FIELDS_AFTER_T.get(cls)
    if get is None:
        names = [f.name for f in dataclasses.fields(cls)]
        if names[0] != "t_us" or len(names) < 3 or not all(f.init for f in dataclasses.fields(cls)):
            return dataclasses.replace(m, t_us=int(t_us))
        get = _FIELDS_AFTER_T[cls] = operator.attrgetter(*names[1:])
    return cls(int(t_us), *get(m))


class Driver:
    """Polls one port; ``nominal_latency_us`` stamps messages that carry no sample time.

    ``poll(t_us)`` returns the messages received by ``t_us``, each stamped; ``last_arrival_us`` of the
    port gives their arrival times in the same order.
    """

    def __init__(self, link, nominal_latency_us: int = 0):
        self.link = link
        self._receive = link.receive
        self.nominal_latency_us = nominal_latency_us
        self.n_received = 0

    def poll(self, t_us: int) -> list:
        msgs = self._receive(t_us)
        if msgs:
            self.n_received += len(msgs)
            for m in msgs:
                if not m.stamped:
                    return self._stamped(msgs, t_us)
        return msgs

    def _stamped(self, msgs: list, t_us: int) -> list:
        t = t_us - self.nominal_latency_us
        return [m if m.stamped else restamp(m, t) for m in msgs]


class SensorDriver(Driver):
    """The driver of the port carrying mag, baro and GNSS: stamps, converts, dispatches by message type.

    Sinks (called in arrival order): ``on_mag(MagSample)``, ``on_baro(t_us, h_amsl_m)``,
    ``on_gnss(GnssNed)`` (3-D fixes only), ``on_fix(GnssFix)`` (every fix, as received, for
    telemetry). ``delivered(sensor, msg, t_arrival_us, t_driver_us)`` sees every message with the
    driver's time ``now()`` of the poll (the latency probe). ``fix_time`` (an ablation): when given,
    every fix is restamped at reception to ``fix_time()``, as if it were current.
    """

    def __init__(self, link, origin: tuple[float, float, float], *, on_mag: Callable, on_baro: Callable,
                 on_gnss: Callable, on_fix: Callable | None = None, delivered: Callable | None = None,
                 now: Callable[[], float] | None = None, fix_time: Callable[[], int] | None = None,
                 nominal_latency_us: int = 0):
        super().__init__(link, nominal_latency_us)
        self.origin = tuple(origin)
        self.on_mag, self.on_baro, self.on_gnss = on_mag, on_baro, on_gnss
        self.on_fix = on_fix
        self.delivered = delivered if delivered is not None else (lambda *a: None)
        self.now = now if now is not None else (lambda: 0.0)
        self.fix_time = fix_time
        self.n_unknown = 0             # messages of a type this driver does not handle (dropped)
        self.n_no_fix = 0              # GNSS fixes without a 3-D lock (no fix, or a position no wire can carry)
        self._handlers = {MagSample: self._mag, BaroSample: self._baro, GnssFix: self._gnss}

    def service(self, t_us: int) -> None:
        """Poll the port and hand each message to its sink (``poll`` inlined: this runs every tick)."""
        msgs = self._receive(t_us)
        if not msgs:
            return
        self.n_received += len(msgs)
        for m in msgs:
            if not m.stamped:
                msgs = self._stamped(msgs, t_us)
                break
        t_drv = self.now()
        handlers = self._handlers
        for m, t_arr in zip(msgs, self.link.last_arrival_us, strict=True):
            h = handlers.get(type(m))
            if h is None:
                self.n_unknown += 1
            else:
                h(m, t_arr, t_drv)

    def _mag(self, m: MagSample, t_arr: int, t_drv: float) -> None:
        self.delivered("mag", m, t_arr, t_drv)
        self.on_mag(m)

    def _baro(self, m: BaroSample, t_arr: int, t_drv: float) -> None:
        self.delivered("baro", m, t_arr, t_drv)
        self.on_baro(m.t_us, altitude_from_pressure(m.pressure_pa))

    def _gnss(self, m: GnssFix, t_arr: int, t_drv: float) -> None:
        if self.fix_time is not None:       # the ablation: the fix is taken as current
            m = restamp(m, self.fix_time())
        self.delivered("gnss", m, t_arr, t_drv)
        if self.on_fix is not None:
            self.on_fix(m)
        g = gnss_to_ned(m, self.origin)
        if g is not None:
            self.on_gnss(g)
        else:
            self.n_no_fix += 1
