"""Ground-station handshake: parameters, commands, TIMESYNC, mission, AUTOPILOT_VERSION, STATUSTEXT events.

Two scheduler tasks (50 Hz each), both with bounded work. ``Gcs.poll_inbound(t_us)`` (task ``gcs_in``)
decodes at most ``MavlinkIn.max_frames`` frames (from at most ``MavlinkIn.max_datagrams`` datagrams; a
flood's excess is dropped and counted, links/mavlink_in.py) and answers them within ``POLL_BUDGET_NS`` of
host time (the rest dropped, counted in ``dropped_busy``; inbound input is non-deterministic anyway).
``Gcs.poll_outbound(t_us)`` (task ``gcs``) sends at most ``PARAMS_PER_POLL`` queued PARAM_VALUEs of a
PARAM_REQUEST_LIST and turns new health transitions into STATUSTEXT. ``Gcs.poll`` does both.

Protocol choices (documented for ground-station authors)
    * Messages addressed to another system (``target_system`` not 0 and not ours) are ignored;
      everything we send back is addressed to the sender.
    * Parameters: the estimator tunables of ``mav_params`` (REAL32, C-cast encoding declared in
      AUTOPILOT_VERSION ``capabilities``). PARAM_SET is type-checked (``param_type`` must be REAL32, as PX4
      insists on the declared type), range-checked (NaN and ±inf always fail) and applied live; accepted or
      not, it is answered with one PARAM_VALUE holding the value now in force (so a rejected set returns
      the old value and a station's retry loop ends; PX4 sends nothing on a type mismatch), and a
      rejection also gets a STATUSTEXT warning naming the parameter and the reason. An unknown name gets
      no PARAM_VALUE (as the parameter protocol says), a STATUSTEXT naming it (as PX4's "unknown param"),
      and is counted.
    * Commands (COMMAND_LONG and COMMAND_INT alike) are all answered with COMMAND_ACK:
      SET_MESSAGE_INTERVAL / GET_MESSAGE_INTERVAL (streamed messages only, else DENIED),
      REQUEST_MESSAGE (AUTOPILOT_VERSION, or any streamed message: sent once, TEMPORARILY_REJECTED while
      it has no content yet; any other message: DENIED), REQUEST_AUTOPILOT_CAPABILITIES; any other
      command: MAV_RESULT_UNSUPPORTED.
    * TIMESYNC: a request (``tc1 == 0``) is answered with ``tc1`` = our sim time in ns and ``ts1`` echoed.
    * MISSION_REQUEST_LIST: MISSION_COUNT 0 (no mission) of the requested mission type.
    * FILE_TRANSFER_PROTOCOL: answered at once by ``ftp.answer`` (no file system: Nak FileNotFound for
      ``@PARAM/param.pck`` and every other path), so a station that tries MAVFTP first falls back to the
      parameter protocol without a timeout.
    * STATUSTEXT events come from health transitions and events only (alignment, GNSS lost / regained,
      GNSS glitch, numeric faults, a stale or timed-out sensor, aiding resets and fallbacks), so they are
      deterministic in lockstep.

Inbound messages make a run non-deterministic by nature (the peer decides what and when); without a
peer nothing arrives and the lockstep output is byte-identical.
"""

from __future__ import annotations

import math
import time

from pymavlink.dialects.v20 import common as mavlink2

from . import ftp
from .health import (
    ESTIMATOR_ATTITUDE,
    ESTIMATOR_GPS_GLITCH,
    ESTIMATOR_POS_HORIZ_ABS,
    NUMERIC_FLAGS,
    SENSOR_STALE,
    SENSOR_TIMEOUT,
)
from .mav_params import MAV_PARAM_TYPE_REAL32, ParamError, f32

PARAMS_PER_POLL = 8
# host time one poll may spend decoding and answering (the first message is always answered): with
# MavlinkIn's frame cap, a flood costs one poll ~0.2-0.3 ms of its 1 ms frame (tests/test_gcs_flood.py)
POLL_BUDGET_NS = 150_000
CAPABILITIES = (mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
                | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT)
FLIGHT_SW_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | 0   # 0.1.0, FIRMWARE_VERSION_TYPE_DEV (0)
CUSTOM_VERSION = b"kfsitl\x00\x00"

_ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
_DENIED = mavlink2.MAV_RESULT_DENIED
_UNSUPPORTED = mavlink2.MAV_RESULT_UNSUPPORTED


def _text(name) -> str:
    """pymavlink gives char[16] fields as str (or bytes in some versions): a clean str."""
    if isinstance(name, bytes):
        name = name.decode("ascii", "replace")
    return name.split("\x00", 1)[0]


class Gcs:
    """One ground-station endpoint of the vehicle; see the module docstring."""

    def __init__(self, mav_out, mav_in, telemetry, params, health=None):
        self.out = mav_out
        self.inp = mav_in
        self.tele = telemetry
        self.params = params
        self.health = health
        self.system_id = mav_out.system_id
        self.component_id = mav_out.component_id
        self._param_queue: list[int] = []
        self._n_transitions = 0
        self._n_aid_events = 0
        self._flags = 0
        self._gnss_seen = False
        self.statustexts: list[tuple[int, int, str]] = []   # (t_us, severity, text), for report and tests
        self.peers: set[tuple[int, int]] = set()
        self.stats: dict[str, int] = {
            "handled": 0, "ignored": 0, "not_for_us": 0, "commands": 0, "commands_unsupported": 0,
            "param_values_sent": 0, "param_sets": 0, "param_sets_rejected": 0, "param_unknown": 0,
            "timesync": 0, "statustext": 0, "gcs_heartbeats": 0, "handler_errors": 0, "ftp_requests": 0,
            "dropped_busy": 0, "param_type_mismatch": 0,
        }
        self._handlers = {
            "HEARTBEAT": self._on_heartbeat, "PARAM_REQUEST_LIST": self._on_param_list,
            "PARAM_REQUEST_READ": self._on_param_read, "PARAM_SET": self._on_param_set,
            "COMMAND_LONG": self._on_command, "COMMAND_INT": self._on_command, "TIMESYNC": self._on_timesync,
            "MISSION_REQUEST_LIST": self._on_mission_list, "FILE_TRANSFER_PROTOCOL": self._on_ftp,
        }

    # ---------------------------------------------------------------- the 50 Hz task
    def poll(self, t_us: int) -> None:
        """Both halves at once (tests, tools): answer what arrived, then the queued and event output."""
        self.poll_inbound(t_us)
        self.poll_outbound(t_us)

    def poll_inbound(self, t_us: int) -> None:
        """Decode and answer inbound messages, bounded (frame cap, ``POLL_BUDGET_NS``). The firmware runs it
        as its own task (``gcs_in``) on ticks apart from the 10 Hz / 1 Hz tasks' (see firmware.py), so a
        flood's bounded cost never lands on the frames that are already the heaviest."""
        if self.inp is not None:
            t_stop_ns = time.perf_counter_ns() + POLL_BUDGET_NS
            msgs = self.inp.poll()
            for k, msg in enumerate(msgs):
                if k and time.perf_counter_ns() > t_stop_ns:
                    # a flood: what this poll cannot answer within its budget is dropped, counted
                    self.stats["dropped_busy"] += len(msgs) - k
                    break
                self.handle(msg, t_us)

    def poll_outbound(self, t_us: int) -> None:
        """Queued PARAM_VALUEs (``PARAMS_PER_POLL``) and STATUSTEXT of new health transitions and events."""
        n = min(PARAMS_PER_POLL, len(self._param_queue))
        if n:
            for i in self._param_queue[:n]:
                self._send_param(t_us, i)
            del self._param_queue[:n]
        self._events(t_us)
        self._aid_events(t_us)

    def handle(self, msg, t_us: int) -> None:
        """Answer one decoded inbound message."""
        handler = self._handlers.get(msg.get_type())
        if handler is None:
            self.stats["ignored"] += 1
            return
        target = getattr(msg, "target_system", 0)
        if target not in (0, self.system_id):
            self.stats["not_for_us"] += 1
            return
        self.stats["handled"] += 1
        try:
            handler(msg, t_us)
        except (ValueError, TypeError, OverflowError, AttributeError):
            # a well-formed frame with odd field values (a peer's bug) must not stop the vehicle
            self.stats["handler_errors"] += 1

    # ---------------------------------------------------------------- handlers
    def _on_heartbeat(self, msg, t_us: int) -> None:
        self.stats["gcs_heartbeats"] += 1
        self.peers.add((msg.get_srcSystem(), msg.get_srcComponent()))

    def _src(self, msg) -> tuple[int, int]:
        return msg.get_srcSystem(), msg.get_srcComponent()

    def _send_param(self, t_us: int, i: int) -> None:
        spec = self.params.specs[i]
        msg = mavlink2.MAVLink_param_value_message(spec.name.encode("ascii"), self.params.value(i),
                                                   MAV_PARAM_TYPE_REAL32, len(self.params), i)
        self.out.send(t_us, msg)
        self.stats["param_values_sent"] += 1

    def _on_param_list(self, msg, t_us: int) -> None:
        # restart the list (a ground station re-requests after a timeout); sent PARAMS_PER_POLL per poll
        self._param_queue = list(range(len(self.params)))

    def _on_param_read(self, msg, t_us: int) -> None:
        if msg.param_index >= 0:
            i = msg.param_index if msg.param_index < len(self.params) else None
        else:
            i = self.params.index(_text(msg.param_id))
        if i is None:
            self.stats["param_unknown"] += 1
            return
        self._send_param(t_us, i)

    def _on_param_set(self, msg, t_us: int) -> None:
        name = _text(msg.param_id)
        i = self.params.index(name)
        if i is None:
            self.stats["param_unknown"] += 1
            self.statustext(t_us, mavlink2.MAV_SEVERITY_WARNING, f"unknown param {name[:16]!r}")
            return
        self.stats["param_sets"] += 1
        if msg.param_type != MAV_PARAM_TYPE_REAL32:
            # every parameter here is REAL32: a value typed otherwise is a station's mistake (PX4 refuses it too)
            self.stats["param_sets_rejected"] += 1
            self.stats["param_type_mismatch"] += 1
            self.statustext(t_us, mavlink2.MAV_SEVERITY_WARNING, f"{name} type {msg.param_type} not REAL32")
        else:
            try:
                self.params.set(name, msg.param_value)
            except ParamError:
                # short enough for STATUSTEXT's 50 characters with any name: "<NAME> <v> out of range [a,b]"
                self.stats["param_sets_rejected"] += 1
                spec = self.params.specs[i]
                self.statustext(t_us, mavlink2.MAV_SEVERITY_WARNING,
                                f"{name} {f32(msg.param_value):.4g} out of range [{spec.min:g},{spec.max:g}]")
        self._send_param(t_us, i)

    def _ack(self, t_us: int, msg, command: int, result: int) -> None:
        src_sys, src_comp = self._src(msg)
        ack = mavlink2.MAVLink_command_ack_message(command, result, 0, 0, src_sys, src_comp)
        self.out.send(t_us, ack)

    def _on_command(self, msg, t_us: int) -> None:
        self.stats["commands"] += 1
        cmd = msg.command
        p1, p2 = float(msg.param1), float(msg.param2)
        if cmd == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            ok = math.isfinite(p1) and self.tele.set_interval(p1, p2, t_us)
            self._ack(t_us, msg, cmd, _ACCEPTED if ok else _DENIED)
        elif cmd == mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL:
            interval = self.tele.interval_us(p1) if math.isfinite(p1) else None
            if interval is None:
                self._ack(t_us, msg, cmd, _DENIED)
            else:
                self._ack(t_us, msg, cmd, _ACCEPTED)
                self.out.send(t_us, mavlink2.MAVLink_message_interval_message(int(p1), interval))
        elif cmd == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            if p1 == mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                self._ack(t_us, msg, cmd, _ACCEPTED)
                self.send_autopilot_version(t_us)
            elif math.isfinite(p1) and self.tele.interval_us(p1) is not None:
                # a streamed message: sent now, or TEMPORARILY_REJECTED when it has no content yet
                # (before alignment, before the first GNSS fix)
                sent = self.tele.send_now(p1, t_us)
                self._ack(t_us, msg, cmd, _ACCEPTED if sent else mavlink2.MAV_RESULT_TEMPORARILY_REJECTED)
            else:
                self._ack(t_us, msg, cmd, _DENIED)
        elif cmd == mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(t_us, msg, cmd, _ACCEPTED)
            self.send_autopilot_version(t_us)
        else:
            self.stats["commands_unsupported"] += 1
            self._ack(t_us, msg, cmd, _UNSUPPORTED)

    def send_autopilot_version(self, t_us: int) -> None:
        custom = list(CUSTOM_VERSION)
        msg = mavlink2.MAVLink_autopilot_version_message(
            CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, custom, [0] * 8, [0] * 8, 0, 0, 0, [0] * 18)
        self.out.send(t_us, msg)

    def _on_timesync(self, msg, t_us: int) -> None:
        if msg.tc1 != 0:      # an answer to someone else's request, or to ours: nothing to do
            return
        self.stats["timesync"] += 1
        self.out.send(t_us, mavlink2.MAVLink_timesync_message(t_us * 1000, msg.ts1))

    def _on_mission_list(self, msg, t_us: int) -> None:
        src_sys, src_comp = self._src(msg)
        mission_type = getattr(msg, "mission_type", 0)
        self.out.send(t_us, mavlink2.MAVLink_mission_count_message(src_sys, src_comp, 0, mission_type))

    def _on_ftp(self, msg, t_us: int) -> None:
        reply = ftp.answer(bytes(msg.payload))
        if reply is None:
            return
        self.stats["ftp_requests"] += 1
        src_sys, src_comp = self._src(msg)
        self.out.send(t_us, mavlink2.MAVLink_file_transfer_protocol_message(0, src_sys, src_comp, reply[0]))

    # ---------------------------------------------------------------- STATUSTEXT
    def statustext(self, t_us: int, severity: int, text: str) -> None:
        text = text[:50]
        self.out.send(t_us, mavlink2.MAVLink_statustext_message(severity, text.encode("ascii", "replace"), 0, 0))
        self.statustexts.append((int(t_us), int(severity), text))
        self.stats["statustext"] += 1

    def _events(self, t_us: int) -> None:
        h = self.health
        if h is None or len(h.transitions) == self._n_transitions:
            return
        for _t_tr, bits in h.transitions[self._n_transitions:]:
            old, self._flags = self._flags, bits
            rose, fell = bits & ~old, old & ~bits
            if rose & ESTIMATOR_ATTITUDE:
                self.statustext(t_us, mavlink2.MAV_SEVERITY_INFO, "EKF: aligned")
            if fell & ESTIMATOR_ATTITUDE:
                self.statustext(t_us, mavlink2.MAV_SEVERITY_CRITICAL, "EKF: attitude lost")
            if fell & ESTIMATOR_POS_HORIZ_ABS:
                self.statustext(t_us, mavlink2.MAV_SEVERITY_WARNING, "EKF: GNSS lost")
            elif rose & ESTIMATOR_POS_HORIZ_ABS:
                if self._gnss_seen:     # the first fix fused after alignment is not a "regain"
                    self.statustext(t_us, mavlink2.MAV_SEVERITY_INFO, "EKF: GNSS regained")
                self._gnss_seen = True
            if rose & ESTIMATOR_GPS_GLITCH:
                self.statustext(t_us, mavlink2.MAV_SEVERITY_WARNING, "EKF: GNSS glitch, fix rejected")
            for name, bit in NUMERIC_FLAGS.items():
                if rose & bit:
                    self.statustext(t_us, mavlink2.MAV_SEVERITY_ERROR, f"EKF: numeric fault {name}")
            for kind, bit in SENSOR_STALE.items():
                if rose & bit:
                    # the IMU is flagged only: it is the filter's one process input (data_validator.py)
                    what = "still propagated" if kind == "imu" else "not fused"
                    self.statustext(t_us, mavlink2.MAV_SEVERITY_WARNING, f"{kind}: stale (stuck value), {what}")
                elif fell & bit:
                    self.statustext(t_us, mavlink2.MAV_SEVERITY_INFO, f"{kind}: fresh again, fused")
            for kind, bit in SENSOR_TIMEOUT.items():
                if rose & bit:
                    self.statustext(t_us, mavlink2.MAV_SEVERITY_WARNING, f"{kind}: no data for over 1 s")
        self._n_transitions = len(h.transitions)

    def _aid_events(self, t_us: int) -> None:
        """Each new aiding reset / fallback event of the health monitor as one STATUSTEXT."""
        h = self.health
        if h is not None and len(h.events) > self._n_aid_events:
            for _t_ev, severity, text in h.events[self._n_aid_events:]:
                self.statustext(t_us, severity, text)
            self._n_aid_events = len(h.events)

    def report(self) -> dict:
        return {**self.stats, "peers": sorted(list(p) for p in self.peers),
                "statustext": [{"t_us": t, "severity": s, "text": x} for t, s, x in self.statustexts]}
