"""Ground truth from an external simulator (mapping ``hil_tcp``), for the run's truth rows.

A foreign simulator (Gazebo, jsbsim_bridge, ...) flies its own vehicle, so our plant's truth says nothing
about it. When it sends ``HIL_STATE_QUATERNION`` (as PX4 SITL takes it for its groundtruth topics; decoded
in ``links.hil_tcp``), every 10 ms truth row takes the **newest simulator truth at or before that tick**
(no interpolation: at the simulator's step of ≤ 4 ms the row is at most one step old), with

* ``q``: the message's ``attitude_quaternion`` [w,x,y,z] body→NED, normalised;
* ``p``: lat/lon/alt converted to the run's home tangent-plane NED with ``pymap3d.geodetic2ned`` about the
  home origin, the projection the firmware applies to GNSS fixes (``firmware_sim.drivers.gnss_to_ned``);
* ``v``: vx/vy/vz (NED).

Rows before the first simulator truth are NaN (not scored: the metrics need finite rows after convergence).
A simulator that sends no ground truth leaves the plant's rows as they are (``truth_source`` "plant").
With simulator truth the plant's sensor-error truth (NEES) does not apply: the composer drops it.
"""

from __future__ import annotations

import numpy as np
import pymap3d

__all__ = ["ExternalTruth", "NEES_OFF_NOTE"]

NEES_OFF_NOTE = ("off: the truth comes from the external simulator; the plant's sensor-error truth "
                 "that NEES needs does not describe it")


class ExternalTruth:
    def __init__(self, source, home: tuple[float, float, float], n_rows: int):
        self.source = source                      # has truth_at(t_us) -> SimTruth | None
        self.home = tuple(float(x) for x in home)
        self.q = np.full((n_rows, 4), np.nan)
        self.v = np.full((n_rows, 3), np.nan)
        self.lla = np.full((n_rows, 3), np.nan)
        self.rows = 0                             # rows that got a simulator truth

    @classmethod
    def for_links(cls, lk, home, n_rows: int) -> ExternalTruth | None:
        """One for a ``hil_tcp`` link set, else None (the run keeps the plant's truth untouched)."""
        if lk.mapping != "hil_tcp":
            return None
        return cls(lk.imu_tx, home, n_rows)          # the PX4 simulator link keeps the simulator's truth

    def record(self, i: int, t_us: int) -> None:
        """Row ``i`` at ``t_us``: the newest simulator truth at or before it (nothing if none yet)."""
        rec = self.source.truth_at(t_us)
        if rec is None or i >= self.q.shape[0]:
            return
        self.q[i] = rec.q_nb
        self.v[i] = rec.v_ned_mps
        self.lla[i] = (rec.lat_deg, rec.lon_deg, rec.alt_m)
        self.rows += 1

    @property
    def received(self) -> bool:
        return self.rows > 0

    def arrays(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, p_ned, v_ned) of the first ``n`` rows, NaN where the simulator had sent nothing yet."""
        q, v, lla = self.q[:n].copy(), self.v[:n].copy(), self.lla[:n]
        p = np.full((n, 3), np.nan)
        ok = np.isfinite(lla).all(axis=1)
        if ok.any():
            nn, ee, dd = pymap3d.geodetic2ned(lla[ok, 0], lla[ok, 1], lla[ok, 2], *self.home)
            p[ok] = np.column_stack([nn, ee, dd])
        return q, p, v
