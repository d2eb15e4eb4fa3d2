"""A hostile simulator on PX4's TCP 4560 interface, run as a SUBPROCESS by tests/test_hostile_sim.py (not a test).

Usage: ``python tests/hostile_sim_peer.py SCENARIO SEED DURATION_S SEED_HOSTILE [TIMEOUT_S]``.

As ``tests/px4_sim_peer.py`` (the run's own plant and sensors as HIL_SENSOR / HIL_GPS, lockstep on
HIL_ACTUATOR_CONTROLS), but every step's bytes also carry, before and after the real frames: random bytes,
real frames with bits flipped, cut or extended, and valid frames (CRC right) with hostile values: NaN, ±inf
and float32-max fields, ``time_usec`` of 0, beyond int64 and in the past, lat/lon beyond ±90/±180,
``fix_type`` 255, over-long payloads, an unknown incompat flag, HIL_STATE_QUATERNION with a zero or NaN
quaternion. Prints ``PORT <n>``, then one JSON line ``{"steps": n, "actuator_msgs": n, "hostile_frames": n}``.
"""

from __future__ import annotations

import json
import random
import socket
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from tests import fuzz_refs as ref  # noqa: E402
from tests.px4_sim_peer import hil_steps  # noqa: E402

NAN, INF = float("nan"), float("inf")


def hostile_frames(rng: random.Random, mav, t: int) -> list[bytes]:
    f = rng.choice((NAN, INF, -INF, 3.4e38, -3.4e38, 0.0, 1e-45))
    # times that go back or cannot be a time; a *forward* jump is left out: in lockstep the simulator's
    # clock is the run's (as in PX4), so a jump ahead ends the steps the run waits for (no crash; not a decoder matter)
    times = (0, 2**64 - 1, 2**63 + 5, max(t - 10**9, 0), max(t - 1, 0))
    msgs = [mavlink2.MAVLink_hil_sensor_message(rng.choice(times), f, f, f, f, f, f, f, f, f, f, f, f, f,
                                                rng.getrandbits(32), rng.getrandbits(8)),
            mavlink2.MAVLink_hil_gps_message(rng.choice(times), 255, rng.getrandbits(31), -rng.getrandbits(31),
                                             rng.getrandbits(31), 65535, 0, 65535, -32768, 32767, -32768, 36000,
                                             255, 0, 0),
            mavlink2.MAVLink_hil_state_quaternion_message(t, [rng.choice((0.0, NAN)), 0, 0, 0], f, f, f,
                                                          2**31 - 1, -2**31, 0, 0, 0, 0, 0, 0, 0, 0, 0)]
    out = []
    for m in msgs:
        frame = bytes(m.pack(mav))
        out.append(frame)
        # corrupted copies (random-field mutations with a right CRC would carry random, forward times)
        out.append(ref.mutate_bytes(rng, frame, ("flip", "trunc", "extend", "byte"))[0])
    out.append(bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 64))))
    return out


def main() -> int:
    scenario, seed, duration_s, hseed = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
    timeout_s = float(sys.argv[5]) if len(sys.argv) > 5 else 30.0
    steps = hil_steps(scenario, seed, duration_s)
    rng = random.Random(hseed)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=51)
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    srv.settimeout(timeout_s)
    print(f"PORT {srv.getsockname()[1]}", flush=True)
    served = answers = hostile = 0
    dec = mavlink2.MAVLink(None)
    dec.robust_parsing = True
    try:
        conn, _ = srv.accept()
        conn.settimeout(timeout_s)
        with conn:
            for t, data in steps:
                junk = hostile_frames(rng, mav, t) if rng.random() < 0.2 else []
                hostile += len(junk)
                # hostile bytes first (a resync run of zeros after them so the real step still parses)
                conn.sendall(b"".join(junk) + (bytes(300) if junk else b"") + data)
                served += 1
                got = False
                while not got:
                    chunk = conn.recv(4096)
                    if not chunk:
                        raise ConnectionError("autopilot closed")
                    for m in dec.parse_buffer(chunk) or []:
                        if m.get_type() == "HIL_ACTUATOR_CONTROLS":
                            answers += 1
                            got = True
    except (OSError, ConnectionError):
        pass
    finally:
        srv.close()
    print(json.dumps({"steps": served, "actuator_msgs": answers, "hostile_frames": hostile}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
