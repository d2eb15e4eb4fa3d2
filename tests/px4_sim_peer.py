"""An external simulator in its own process (not a test): the simulator side of PX4's TCP 4560 interface.

Usage: ``python tests/px4_sim_peer.py SCENARIO SEED DURATION_S [TIMEOUT_S] [--hil-state NORTH_OFFSET_M]``.

It flies the run's own plant and sensor models for ``SCENARIO`` / ``SEED`` (as ``hil/run.py`` does, inline),
encodes every sample as the in-process HIL link would (``links.mavlink_hil.HilLink``, no impairments: the
same HIL_SENSOR / HIL_GPS bytes, grouped by send time), then listens on an ephemeral loopback TCP port, prints
``PORT <n>``, accepts one autopilot and serves it in lockstep: each step's frames, then it waits for that
step's ``HIL_ACTUATOR_CONTROLS`` (pymavlink parser) before the next step. Every socket operation has a timeout
(``TIMEOUT_S``, default 20 s); it ends when the steps run out or the autopilot closes the connection, and prints
one JSON line ``{"steps": served, "actuator_msgs": n, "bad_time": k}`` (``bad_time``: answers whose
``time_usec`` was not the step's).

``--hil-state N``: every step also starts with a ``HIL_STATE_QUATERNION`` (PX4's groundtruth message) built
from the plant's truth at that tick, its position moved ``N`` m north (lat/lon/alt by ``pymap3d.ned2geodetic``
about home), so a test can tell the simulator's truth from the run's own plant truth.
"""

from __future__ import annotations

import json
import socket
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pymap3d  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from hil.run import TICK_US, world_field_ned_gauss  # noqa: E402
from hil.scenario import load_scenario  # noqa: E402
from hil.sensors import SensorSuite, load_profile  # noqa: E402
from hil.vehicle import make_plant  # noqa: E402
from links.mavlink_hil import HilLink  # noqa: E402


def state_quaternion_frames(tb, home, north_offset_m: float, mav) -> dict[int, bytes]:
    """HIL_STATE_QUATERNION per truth sample of a block, position shifted ``north_offset_m`` north."""
    p = tb.p_ned_m
    lat, lon, alt = pymap3d.ned2geodetic(p[:, 0] + north_offset_m, p[:, 1], p[:, 2], *home)
    out = {}
    for i, t in enumerate(tb.t_us.tolist()):
        q, w, v = tb.q_nb[i], tb.omega_b_rps[i], tb.v_ned_mps[i]
        m = mavlink2.MAVLink_hil_state_quaternion_message(
            int(t), [float(x) for x in q], float(w[0]), float(w[1]), float(w[2]),
            int(round(lat[i] * 1e7)), int(round(lon[i] * 1e7)), int(round(alt[i] * 1e3)),
            *(int(round(x * 100.0)) for x in v), 0, 0, 0, 0, 0)
        out[int(t)] = m.pack(mav)
        mav.seq = (mav.seq + 1) & 0xFF
    return out


def hil_steps(scenario: str, seed: int, duration_s: float,
              north_offset_m: float | None = None) -> list[tuple[int, bytes]]:
    sc = load_scenario(scenario)
    home = (sc["home"]["lat_deg"], sc["home"]["lon_deg"], sc["home"]["alt_m"])
    plant = make_plant(sc, TICK_US, seed)
    plant.start()
    profile = load_profile(sc["sensor_profile"])
    sensors = SensorSuite.from_profile(profile, seed, home, world_field_ned_gauss(*home),
                                       faults=sc.get("fault") or None)
    link = HilLink("sim")
    wire: list[tuple[int, bytes]] = []
    transmit = link.channel.transmit

    def tap(t, data=None, **kw):
        wire.append((int(t), bytes(data)))
        return transmit(t, data, **kw)

    link.channel.transmit = tap
    n = int(round(duration_s * 1e6 / TICK_US))
    done = 0
    truth: dict[int, bytes] = {}
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=51)
    while done < n:
        tb = plant.step_block(min(1000, n - done))
        if north_offset_m is not None:
            truth.update(state_quaternion_frames(tb, home, north_offset_m, mav))
        imu_emit_us, imu = sensors.imu.emit(tb)
        for t, s in zip(imu_emit_us.tolist(), imu, strict=True):
            link.send(t, s)
        for model, extra in ((sensors.mag, 0), (sensors.baro, 0), (sensors.gnss, sensors.gnss.latency_us)):
            emit_us, msgs = model.emit(tb)
            for t, s in zip(emit_us.tolist(), msgs, strict=True):
                link.send(t + extra, s)
        link.flush(int(tb.t_us[-1]))
        done += len(tb.t_us)
    steps: dict[int, bytearray] = {}
    for t, b in wire:
        steps.setdefault(t, bytearray(truth.get(t, b""))).extend(b)     # the step's truth first
    return sorted((t, bytes(b)) for t, b in steps.items())


def main() -> int:
    args = sys.argv[1:]
    north_offset_m = None
    if "--hil-state" in args:
        k = args.index("--hil-state")
        north_offset_m = float(args[k + 1])
        del args[k:k + 2]
    scenario, seed, duration_s = args[0], int(args[1]), float(args[2])
    timeout_s = float(args[3]) if len(args) > 3 else 20.0
    steps = hil_steps(scenario, seed, duration_s, north_offset_m)
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    srv.settimeout(timeout_s)
    print(f"PORT {srv.getsockname()[1]}", flush=True)
    served = answers = bad_time = 0
    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    try:
        conn, _ = srv.accept()
        conn.settimeout(timeout_s)
        with conn:
            for t, data in steps:
                conn.sendall(data)
                served += 1
                got = False
                while not got:                       # lockstep: this step's answer before the next step
                    chunk = conn.recv(4096)
                    if not chunk:
                        raise ConnectionError("autopilot closed")
                    for m in mav.parse_buffer(chunk) or []:
                        if m.get_type() == "HIL_ACTUATOR_CONTROLS":
                            answers += 1
                            bad_time += m.time_usec != t
                            got = True
    except (OSError, ConnectionError):
        pass
    finally:
        srv.close()
    print(json.dumps({"steps": served, "actuator_msgs": answers, "bad_time": bad_time}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
