"""Land detector on the estimate alone: MAV_LANDED_STATE for EXTENDED_SYS_STATE.

The firmware never reads the plant, so "landed" is inferred, as PX4's land detector infers it, from what the
estimator says: horizontal speed, vertical speed and height above home (NED ``p_d`` about the home the firmware
was configured with, metres, down positive). PX4 also uses thrust and, for fixed wings, airspeed and horizontal
acceleration; this firmware commands no actuators and has no airspeed sensor, so the height above home stands
in for "low thrust": a vehicle holding still well above home is in the air.

States (``mavlink2.MAV_LANDED_STATE_*``)
    UNDEFINED   before the estimator is aligned (there is no estimate to judge).
    ON_GROUND   every "still" condition held for ``land_time_s`` (PX4's trigger time): horizontal speed
                ``< v_xy_max_mps``, ``|v_d| < v_z_max_mps`` and height above home ``< h_max_m``.
    IN_AIR      one of them failed for ``takeoff_time_s`` (short, as PX4 leaves "landed" quickly).
    TAKEOFF     IN_AIR after a detected ON_GROUND → IN_AIR transition, until the height above home reaches
                ``transition_h_m`` or the climb stops (``-v_d < v_z_max_mps``): the vehicle has just left
                the ground and is climbing out. Never entered by a run that starts in the air.
    LANDING     IN_AIR below ``transition_h_m`` and descending faster than ``v_z_max_mps``: the approach to
                the ground; it ends on touchdown (ON_GROUND after the trigger time) or on a climb.

The first evaluation after alignment takes the state from the conditions at once (a run launched in the air is
IN_AIR from its first report, not after a hysteresis from an assumed ON_GROUND). ``update`` is called on a fixed
sim-time grid (the telemetry task's 100 ms), so the state is a function of the estimate and sim time only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

UNDEFINED = mavlink2.MAV_LANDED_STATE_UNDEFINED
ON_GROUND = mavlink2.MAV_LANDED_STATE_ON_GROUND
IN_AIR = mavlink2.MAV_LANDED_STATE_IN_AIR
TAKEOFF = mavlink2.MAV_LANDED_STATE_TAKEOFF
LANDING = mavlink2.MAV_LANDED_STATE_LANDING
STATE_NAMES = {UNDEFINED: "UNDEFINED", ON_GROUND: "ON_GROUND", IN_AIR: "IN_AIR", TAKEOFF: "TAKEOFF",
               LANDING: "LANDING"}


@dataclass(frozen=True)
class LandDetectorConfig:
    """Thresholds (SI units) and hysteresis times; the presets follow the magnitudes of PX4's defaults."""

    v_xy_max_mps: float
    v_z_max_mps: float
    h_max_m: float
    land_time_s: float
    takeoff_time_s: float
    transition_h_m: float


# a fixed wing rolls on the ground (taxi) and lands fast: PX4's LNDFW_* magnitudes
FIXED_WING = LandDetectorConfig(v_xy_max_mps=5.0, v_z_max_mps=1.0, h_max_m=5.0, land_time_s=2.0,
                                takeoff_time_s=0.3, transition_h_m=30.0)
# a multirotor on the ground is still: PX4's LNDMC_* magnitudes
MULTIROTOR = LandDetectorConfig(v_xy_max_mps=1.5, v_z_max_mps=0.5, h_max_m=2.0, land_time_s=1.0,
                                takeoff_time_s=0.3, transition_h_m=5.0)


def config_for(mav_type: int) -> LandDetectorConfig:
    """The preset for a HEARTBEAT ``MAV_TYPE``: fixed wing for planes, multirotor for everything else."""
    return FIXED_WING if mav_type == mavlink2.MAV_TYPE_FIXED_WING else MULTIROTOR


class LandDetector:
    """See the module docstring. ``state`` is a ``MAV_LANDED_STATE``; ``transitions`` logs (t_us, state)."""

    def __init__(self, cfg: LandDetectorConfig = FIXED_WING):
        self.cfg = cfg
        self.state = UNDEFINED
        self.landed: bool | None = None       # the hysteresised ground/air decision (None: no estimate yet)
        self._pending_since_us: int | None = None
        self._took_off = False                 # TAKEOFF latch: set on a ground → air transition
        self.transitions: list[tuple[int, int]] = []

    def still(self, v_ned_mps, p_ned_m) -> bool:
        """The instantaneous "on the ground" conditions (NaN anywhere: not still)."""
        vn, ve, vd = (float(v) for v in v_ned_mps)
        height_m = -float(p_ned_m[2])
        c = self.cfg
        return (math.hypot(vn, ve) < c.v_xy_max_mps and abs(vd) < c.v_z_max_mps and height_m < c.h_max_m)

    def update(self, t_us: int, aligned: bool, v_ned_mps=None, p_ned_m=None) -> int:
        """One evaluation at sim time ``t_us`` (µs); returns the state."""
        if not aligned or v_ned_mps is None or p_ned_m is None:
            self.landed, self._pending_since_us, self._took_off = None, None, False
            return self._set(t_us, UNDEFINED)
        still = self.still(v_ned_mps, p_ned_m)
        if self.landed is None:
            self.landed = still
        elif still != self.landed:
            if self._pending_since_us is None:
                self._pending_since_us = t_us
            hold_s = self.cfg.land_time_s if still else self.cfg.takeoff_time_s
            if t_us - self._pending_since_us >= round(hold_s * 1e6):
                self.landed, self._pending_since_us = still, None
                self._took_off = not still
        else:
            self._pending_since_us = None
        return self._set(t_us, self._classify(v_ned_mps, p_ned_m))

    def _classify(self, v_ned_mps, p_ned_m) -> int:
        if self.landed:
            self._took_off = False
            return ON_GROUND
        vd, height_m = float(v_ned_mps[2]), -float(p_ned_m[2])
        c = self.cfg
        if self._took_off:
            if height_m < c.transition_h_m and -vd >= c.v_z_max_mps:
                return TAKEOFF
            self._took_off = False             # climbed out, or stopped climbing: an ordinary flight
        if height_m < c.transition_h_m and vd > c.v_z_max_mps:
            return LANDING
        return IN_AIR

    def _set(self, t_us: int, state: int) -> int:
        if state != self.state:
            self.transitions.append((int(t_us), int(state)))
            self.state = state
        return state
