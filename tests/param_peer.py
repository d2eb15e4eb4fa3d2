"""A ground station that sends bad PARAM_SETs, run as a SUBPROCESS by tests/test_param_set_hostile.py (not a test).

    python tests/param_peer.py [--timeout 20] [--key HEX] CASE ...      CASE = NAME:VALUE:TYPE

It opens ``udpin:127.0.0.1:0``, prints ``PORT <n>``, waits for the vehicle's HEARTBEAT, then for each case
sends PARAM_SET(NAME, float(VALUE), TYPE) (``nan``/``inf`` allowed) every 0.5 s until the vehicle answers
with a PARAM_VALUE of that name or 2 s pass, and collects every STATUSTEXT. With ``--key`` it signs what it
sends. Prints one JSON line: {case: {"param_value": value or None, "param_type": ...}, "statustext": [...]}.
"""

from __future__ import annotations

import argparse
import json
import os
import time


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--timeout", type=float, default=20.0)
    ap.add_argument("--key", default=None)
    ap.add_argument("cases", nargs="+")
    args = ap.parse_args()
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    print(f"PORT {conn.port.getsockname()[1]}", flush=True)
    if args.key:
        conn.setup_signing(bytes.fromhex(args.key), sign_outgoing=True)
    deadline = time.monotonic() + args.timeout
    texts: list[str] = []
    conn.message_hooks.append(lambda c, m: texts.append(m.text) if m.get_type() == "STATUSTEXT" else None)
    out: dict = {"statustext": texts}
    hb = None
    while hb is None and time.monotonic() < deadline:
        hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
    if hb is None:
        out["error"] = "no heartbeat"
        print(json.dumps(out), flush=True)
        return 3
    vid, vcomp = hb.get_srcSystem(), hb.get_srcComponent()
    for case in args.cases:
        name, value, ptype = case.split(":")
        reply = None
        end = min(deadline, time.monotonic() + 2.0)
        next_send = 0.0
        while reply is None and time.monotonic() < end:
            if time.monotonic() >= next_send:
                conn.mav.param_set_send(vid, vcomp, name.encode(), float(value), int(ptype))
                next_send = time.monotonic() + 0.5
            m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.1)
            if m is not None and m.param_id == name:
                reply = m
        out[case] = {"param_value": None if reply is None else reply.param_value,
                     "param_type": None if reply is None else reply.param_type}
    t_end = time.monotonic() + 0.5              # the last STATUSTEXTs
    while time.monotonic() < t_end:
        conn.recv_match(blocking=True, timeout=0.1)
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
