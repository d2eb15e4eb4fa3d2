"""A flooding ground station, run as a SUBPROCESS by tests/test_gcs_flood.py (not a test).

    python tests/flood_peer.py [--rate 10000] [--timeout 60]

It opens ``mavutil.mavlink_connection("udpin:127.0.0.1:0")`` (the OS picks the port), prints ``PORT <n>``,
waits for the vehicle's first HEARTBEAT, then sends pymavlink-encoded messages to the vehicle's address at
``--rate`` messages per second (bursts every 5 ms), one message per datagram, cycling through what a
ground station sends and what makes the vehicle work: HEARTBEAT, PARAM_SET (unknown name, out of range:
both rejected, so the flood changes no estimate),
PARAM_REQUEST_READ, COMMAND_LONG (REQUEST_MESSAGE, an unsupported command), TIMESYNC, and a corrupt frame.
It stops when the vehicle has been silent for 1 s (the run ended) or at ``--timeout``, and prints one JSON
line: messages sent, seconds flooded, the achieved rate, and what it received.
"""

from __future__ import annotations

import argparse
import json
import os
import time


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rate", type=float, default=10_000.0)
    ap.add_argument("--timeout", type=float, default=60.0)
    args = ap.parse_args()
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    print(f"PORT {conn.port.getsockname()[1]}", flush=True)
    mav = conn.mav
    out = {"sent": 0, "received": 0, "statustext": 0, "param_value": 0}
    deadline = time.monotonic() + args.timeout
    sock = conn.port
    sock.settimeout(0.2)
    hb = addr = None
    while hb is None and time.monotonic() < deadline:
        try:
            data, addr = sock.recvfrom(65536)
        except TimeoutError:
            continue
        hb = next((m for m in mav.parse_buffer(data) or [] if m.get_type() == "HEARTBEAT"), None)
    if hb is None:
        out["error"] = "no heartbeat"
        print(json.dumps(out), flush=True)
        return 3
    vid, vcomp = hb.get_srcSystem(), hb.get_srcComponent()
    L = mavutil.mavlink
    msgs = [mav.heartbeat_encode(L.MAV_TYPE_GCS, L.MAV_AUTOPILOT_INVALID, 0, 0, 0),
            mav.param_set_encode(vid, vcomp, b"EKF_NO_SUCH", 7.0, L.MAV_PARAM_TYPE_REAL32),
            mav.param_set_encode(vid, vcomp, b"EKF_GPS_P_GATE", 500.0, L.MAV_PARAM_TYPE_REAL32),
            mav.param_request_read_encode(vid, vcomp, b"EKF_MAG_GATE", -1),
            mav.command_long_encode(vid, vcomp, L.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0),
            mav.command_long_encode(vid, vcomp, L.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 10),
            mav.timesync_encode(0, 12345)]
    frames = [bytes(m.pack(mav)) for m in msgs]
    bad = bytearray(frames[2])
    bad[12] ^= 0x40                     # a corrupt PARAM_SET
    frames.append(bytes(bad))
    sock.setblocking(False)
    period = 0.005
    per_burst = max(1, int(round(args.rate * period)))
    t_start = time.monotonic()
    last_rx = t_start
    k = 0
    next_burst = t_start
    while time.monotonic() < deadline:
        now = time.monotonic()
        if now >= next_burst:
            for _ in range(per_burst):
                try:
                    sock.sendto(frames[k % len(frames)], addr)
                except (BlockingIOError, ConnectionRefusedError):
                    pass
                k += 1
            out["sent"] = k
            next_burst += period
        while True:                      # drain what the vehicle sends (non-blocking)
            try:
                data, _ = sock.recvfrom(65536)
            except (BlockingIOError, ConnectionRefusedError):
                break
            last_rx = time.monotonic()
            for m in mav.parse_buffer(data) or []:
                out["received"] += 1
                if m.get_type() == "STATUSTEXT":
                    out["statustext"] += 1
                elif m.get_type() == "PARAM_VALUE":
                    out["param_value"] += 1
        if time.monotonic() - last_rx > 1.0:
            break
        time.sleep(max(0.0, min(next_burst - time.monotonic(), 0.002)))
    flooded = max(last_rx - t_start, 1e-9)
    out["seconds"] = round(flooded, 3)
    out["rate"] = round(k / (time.monotonic() - t_start), 1)
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
