"""Autopilot side of PX4's simulator MAVLink interface: a TCP client to an external simulator (port 4560).

In PX4 SITL the simulator (Gazebo Classic's MAVLink plugin, jMAVSim, ...) is the TCP **server** on port
4560 and the autopilot connects to it as a client. The simulator sends ``HIL_SENSOR`` (IMU, and mag and
baro with their ``fields_updated`` bits) and ``HIL_GPS``; the autopilot answers with ``HIL_ACTUATOR_CONTROLS``
(and ``HEARTBEAT``). In lockstep the simulator steps once per actuator message, and the autopilot's clock is
the ``time_usec`` of the sensor messages.

``Px4SimulatorClient`` does the autopilot side with pymavlink: the received byte stream goes into the same
parser and sample conversion as the in-process HIL link (``links.mavlink_hil.HilLink.feed``), so the drivers
get the same ``ImuSample`` / ``MagSample`` / ``BaroSample`` / ``GnssFix`` objects, stamped with ``time_usec``.

Ground truth: a simulator that also sends ``HIL_STATE_QUATERNION`` (as PX4's simulator interface takes it for
its groundtruth topics) gets each one decoded into a ``SimTruth`` (``t_us`` = ``time_usec``, ``q_nb`` [w,x,y,z]
body→NED normalised, ``v_ned_mps`` from cm/s, ``lat_deg``/``lon_deg`` from 1e-7°, ``alt_m`` from mm, the same
height as HIL_GPS carries, ``omega_b_rps``), appended to ``truth`` for the link above; ``stats["truth_msgs"]``
counts them. One with a non-finite or far-from-unit quaternion, non-finite rates or a latitude / longitude out
of range is dropped and counted in ``stats["truth_rejected"]``; nothing here raises on a bad frame.

Determinism: the data come from another process at host time, so a run fed from here is **not**
deterministic by nature (TCP guarantees the bytes, not the timing). The in-process HIL mapping
(``--links hil``) is the deterministic one.

Bounded: ``connect`` gives up after ``connect_timeout_s``; ``recv(timeout_s)`` waits at most that long;
``close()`` closes the socket (also as a context manager). A connection refused or timed out raises
``SimulatorLinkError`` (one line).
"""

from __future__ import annotations

import math
import select
import socket
import time
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from .mavlink_hil import HilLink

__all__ = ["PX4_SIM_PORT", "Px4SimulatorClient", "SimTruth", "SimulatorLinkError", "truth_from_state_quaternion"]

PX4_SIM_PORT = 4560
_HIL_STATE_QUATERNION_ID = mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION


@dataclass
class SimTruth:
    """The simulator's ground truth at ``t_us`` (from one HIL_STATE_QUATERNION)."""

    t_us: int
    q_nb: np.ndarray          # (4,) [w,x,y,z], body FRD -> NED, unit norm
    v_ned_mps: np.ndarray     # (3,)
    lat_deg: float
    lon_deg: float
    alt_m: float              # as HIL_GPS: the height the simulator carries (ours: WGS84 ellipsoid)
    omega_b_rps: np.ndarray   # (3,) body rates


def truth_from_state_quaternion(m) -> SimTruth | None:
    """A ``SimTruth`` from a pymavlink HIL_STATE_QUATERNION, or None when it is not a valid state."""
    try:
        q = np.array(m.attitude_quaternion, dtype=np.float64)
        w = np.array((m.rollspeed, m.pitchspeed, m.yawspeed), dtype=np.float64)
        lat, lon, alt = m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3
        v = np.array((m.vx, m.vy, m.vz), dtype=np.float64) * 0.01
        t = int(m.time_usec)
    except (AttributeError, TypeError, ValueError):
        return None
    if q.shape != (4,) or not (np.all(np.isfinite(q)) and np.all(np.isfinite(w))):
        return None
    nq = math.sqrt(float(q @ q))
    if not 0.9 < nq < 1.1 or not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0) or not math.isfinite(alt):
        return None
    return SimTruth(t, q / nq, v, lat, lon, alt, w)


class SimulatorLinkError(OSError):
    """The simulator cannot be reached; ``str(exc)`` is one line."""


class Px4SimulatorClient:
    def __init__(self, host: str = "127.0.0.1", port: int = PX4_SIM_PORT, connect_timeout_s: float = 5.0,
                 system_id: int = 1, component_id: int = 1, gnss_speed_acc_mps: float = 0.3):
        self.host, self.port = host, int(port)
        self.hil = HilLink("px4_sim", gnss_speed_acc_mps=gnss_speed_acc_mps)
        self._mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.t_sim_us = 0                  # newest HIL_SENSOR time_usec: the autopilot's clock in lockstep
        self.stats = {"bytes_in": 0, "bytes_out": 0, "actuator_msgs": 0, "truth_msgs": 0, "truth_rejected": 0}
        self.truth: list[SimTruth] = []    # decoded, not yet taken by the link above
        self.hil.on_other = self._on_other
        self._sock = None
        try:                                          # a host name that does not resolve will not start to
            socket.getaddrinfo(host, self.port, socket.AF_INET, socket.SOCK_STREAM)
        except (socket.gaierror, UnicodeError) as e:
            raise SimulatorLinkError(f"cannot connect to the simulator at tcp {host}:{self.port}: "
                                     f"cannot resolve host {host!r} ({e})") from None
        deadline = time.monotonic() + connect_timeout_s
        last = None
        while time.monotonic() < deadline:            # the simulator may start a moment after us
            try:
                self._sock = socket.create_connection((host, self.port), timeout=max(0.05, deadline - time.monotonic()))
                break
            except OSError as e:
                last = e
                time.sleep(0.05)
        if self._sock is None:
            raise SimulatorLinkError(f"cannot connect to the simulator at tcp {host}:{self.port} within "
                                     f"{connect_timeout_s:g} s ({last})")
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock.setblocking(False)
        self.closed = False

    # ---------------- autopilot → simulator ----------------
    def _send(self, msg) -> None:
        buf = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) & 0xFF
        self._sock.setblocking(True)
        try:
            self._sock.sendall(buf)
        finally:
            self._sock.setblocking(False)
        self.stats["bytes_out"] += len(buf)

    def heartbeat(self) -> None:
        self._send(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_AUTOPILOT_GENERIC,
                                                      0, 0, mavlink2.MAV_STATE_ACTIVE, 3))

    def send_actuators(self, t_us: int, controls, mode: int = 0, flags: int = 0) -> None:
        """HIL_ACTUATOR_CONTROLS: 16 normalised controls (missing ones 0), time_usec = the autopilot's time."""
        c = [float(x) for x in controls][:16]
        c += [0.0] * (16 - len(c))
        self._send(mavlink2.MAVLink_hil_actuator_controls_message(max(int(t_us), 0), c, mode, flags))
        self.stats["actuator_msgs"] += 1

    # ---------------- simulator → autopilot ----------------
    def recv(self, timeout_s: float = 0.0) -> list:
        """Samples decoded from what arrives within ``timeout_s`` (returns early once something came)."""
        sock = self._sock
        r, _, _ = select.select([sock], [], [], max(0.0, timeout_s))
        if not r:
            return []
        chunks = []
        while True:
            try:
                data = sock.recv(65536)
            except BlockingIOError:
                break
            if not data:
                if not chunks:
                    raise SimulatorLinkError(f"the simulator at tcp {self.host}:{self.port} closed the connection")
                break
            chunks.append(data)
        data = b"".join(chunks)
        self.stats["bytes_in"] += len(data)
        self.hil.feed(self.t_sim_us, data)
        out = self.hil.receive(self.t_sim_us)
        for m in out:
            if m.t_us > self.t_sim_us and type(m).__name__ == "ImuSample":
                self.t_sim_us = m.t_us
        return out

    def _on_other(self, m) -> bool:
        """A valid frame the HIL parser does not use: HIL_STATE_QUATERNION is taken as ground truth."""
        if getattr(m, "get_msgId", None) is None or m.get_msgId() != _HIL_STATE_QUATERNION_ID:
            return False
        rec = truth_from_state_quaternion(m)
        if rec is None:
            self.stats["truth_rejected"] += 1
        else:
            self.stats["truth_msgs"] += 1
            self.truth.append(rec)
        return True

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
