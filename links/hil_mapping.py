"""Link mappings: which transport carries which sensor, built in one place for the composer.

``default``: IMU on a direct (SPI-like) wire into the driver's FIFO (scenario ``[links.imu]`` ``latency_us``,
``jitter_us``: 0 by default, since the IMU samples on the scheduler's own 1 kHz grid; with latency + jitter past
a tick a read finds the FIFO empty and the next one finds two samples); magnetometer, barometer and GNSS as
DroneCAN transfers on one 1 Mbit/s CAN bus, through the scenario's ``[links.can]`` channel (none by default).
(Telemetry over MAVLink and state over zenoh are outputs, set up by
the composer.)

``hil``: every sensor over MAVLink ``HIL_SENSOR`` (1 kHz IMU, with mag and baro when sampled) and
``HIL_GPS``, PX4 SITL style (``links.mavlink_hil``), through a seeded channel model.

``zenoh``: every sensor published on ``kfsitl/<vehicle>/in/<kind>`` over a real zenoh peer session on loopback
and subscribed by the firmware's session (``links.zenoh_sensors``); deterministic in lockstep (each receive waits,
bounded, for the samples due), ``late`` counts the ones that were not there in time. Other processes may publish
on the same keys by connecting to the endpoint in the report (``zenoh_sensors_link.listen``): that input is
non-deterministic by nature.

``hil_tcp``: every sensor from an **external simulator** over PX4's simulator interface: the run connects, as PX4
does, to the simulator's TCP server (``px4_sim`` = ``HOST:PORT``, else the environment variable
``KFSITL_PX4_SIM``, else ``127.0.0.1:4560``), takes ``HIL_SENSOR``/``HIL_GPS`` and answers each step with
``HIL_ACTUATOR_CONTROLS``, lockstep by the simulator's ``time_usec`` (``links.px4_sim_link``). The run's own plant
still steps; its samples are not used. The report scores against the simulator's ``HIL_STATE_QUATERNION`` ground
truth when it sends it (hil/external_truth.py), else against the plant's truth (then the simulator must fly the
run's scenario, as ``tests/px4_sim_peer.py`` does by replaying it). Non-deterministic by nature.

``build_links(mapping, rng_for, ...)`` returns a ``LinkSet``:

* ``imu_tx`` / ``sensor_tx``: where the simulator sends IMU and mag/baro/GNSS samples (``send(t_us, msg)``);
* ``imu_rx`` / ``sensor_rx``: what the firmware's IMU and sensor drivers poll (``receive(t_us)`` plus
  ``last_arrival_us``);
* ``sensor_nominal_latency_us``: what the sensor driver subtracts from the reception time of a message that
  carries no sample time (DroneCAN mag and baro; every HIL message carries one);
* ``report()``: the per-link statistics for report.json ``links``;
* ``flush(t_us)``: called by the composer after it sent a block of samples up to ``t_us``: a link that builds
  its frames in send-time order (HIL) encodes and transmits them then, on the simulator's side of the loop.

``rng_for(name)`` gives the seeded generator of a named stream (``"link/can"``, ``"link/hil"``), so each
link's impairments draw from their own stream and the mapping never changes another stream's draws.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .channel import ChannelConfig
from .direct import DirectLink
from .dronecan_link import DroneCanLink
from .mavlink_hil import HilLink

MAPPINGS = ("default", "hil", "zenoh", "hil_tcp")
CAN_NOMINAL_LATENCY_US = 200   # one classic-CAN frame at 1 Mbit/s plus driver time
# a sensor node drops a transfer still queued 10 ms after it was ready: libuavcan's (UAVCAN v0) default
# publisher TX timeout. On the default run's bus (2.6 % load, waits < 2 ms) it never fires; on a saturated
# bus it is where the overflow goes (tests/test_can_bus.py)
CAN_TX_TIMEOUT_US = 10_000
PX4_SIM_ENV = "KFSITL_PX4_SIM"


class LinkSetupError(ValueError):
    """A link of the mapping cannot be set up (bad address, simulator not there); ``str`` is one line."""


@dataclass
class LinkSet:
    mapping: str
    imu_tx: object
    sensor_tx: object
    imu_rx: object
    sensor_rx: object
    sensor_nominal_latency_us: int
    _report: Callable[[], dict]
    _flush: Callable[[int], None] | None = None
    _close: Callable[[], None] | None = None

    def report(self) -> dict:
        return self._report()

    def flush(self, t_until_us: int) -> None:
        """Encode and transmit what was sent up to ``t_until_us`` (after the composer sent a block)."""
        if self._flush is not None:
            self._flush(t_until_us)

    def close(self) -> None:
        """Close the link's sessions and sockets (idempotent; ``report()`` of such a mapping closes them too,
        as the composer takes the report once, after the loop)."""
        if self._close is not None:
            self._close()


def channel_from_table(table: dict | None, where: str = "links.hil") -> ChannelConfig:
    """A ``ChannelConfig`` from a scenario table (keys are ChannelConfig's fields); ValueError names the key."""
    if not table:
        return ChannelConfig()
    fields = ChannelConfig.__dataclass_fields__
    for k in table:
        if k not in fields:
            raise ValueError(f"'{where}.{k}' is not a channel setting (allowed: {', '.join(sorted(fields))})")
    kw = dict(table)
    for k in ("latency_us", "reorder_delay_us", "overhead_bytes"):
        if k in kw:
            if isinstance(kw[k], bool) or not isinstance(kw[k], int):
                raise ValueError(f"'{where}.{k}' must be an integer number of µs/bytes, got {kw[k]!r}")
    try:
        return ChannelConfig(**kw)
    except (TypeError, ValueError) as e:
        raise ValueError(f"'{where}': {e}") from None


def build_links(mapping: str, rng_for: Callable[[str], np.random.Generator], *,
                hil_channel: ChannelConfig | None = None, can_channel: ChannelConfig | None = None,
                gnss_speed_acc_mps: float = 0.3,
                zenoh_vehicle: str = "sitl1", zenoh_sensor_listen: str | None = None,
                px4_sim: str | None = None, px4_sim_connect_timeout_s: float = 10.0,
                imu_latency_us: int = 0, imu_jitter_us: int = 0) -> LinkSet:
    if mapping == "default":
        imu = DirectLink("imu", imu_latency_us, imu_jitter_us, rng=rng_for("link/imu"))
        can = DroneCanLink("can", rng=rng_for("link/can"), channel=can_channel, tx_timeout_us=CAN_TX_TIMEOUT_US)

        def report() -> dict:
            return {"imu": dict(imu.stats), "imu_fifo": dict(imu.fifo), "can": dict(can.stats),
                    **{f"can/{k}": dict(can.kind_stats[k]) for k in ("mag", "baro", "gnss")},
                    "can_bus": can.summary()}

        return LinkSet("default", imu, can, imu, can, CAN_NOMINAL_LATENCY_US, report)
    if mapping == "hil":
        hil = HilLink("hil", rng=rng_for("link/hil"), channel=hil_channel, gnss_speed_acc_mps=gnss_speed_acc_mps)

        def report() -> dict:
            # "hil": the per-link counters (MAVLink messages); "hil_link": samples per kind, bytes, parser, channel
            return {"hil": dict(hil.stats), "hil_link": hil.summary()}

        return LinkSet("hil", hil, hil, hil.port("imu"), hil.port("sensors"), 0, report, hil.flush)
    if mapping == "zenoh":
        from .zenoh_sensors import ZenohSensorLink

        zl = ZenohSensorLink("zenoh_sensors", zenoh_vehicle, listen=zenoh_sensor_listen)

        def report() -> dict:
            zl.close()              # the report is taken once, after the loop: own samples never seen are dropped
            return {"zenoh_sensors": dict(zl.stats), "zenoh_sensors_link": zl.summary()}

        return LinkSet("zenoh", zl, zl, zl.port("imu"), zl.port("sensors"), 0, report, None, zl.close)
    if mapping == "hil_tcp":
        import os

        from .hil_tcp import SimulatorLinkError
        from .px4_sim_link import Px4SimLink, parse_sim_address

        addr = px4_sim or os.environ.get(PX4_SIM_ENV) or "127.0.0.1:4560"
        try:
            host, port = parse_sim_address(addr)
            sim = Px4SimLink("px4_sim", host, port, connect_timeout_s=px4_sim_connect_timeout_s,
                             gnss_speed_acc_mps=gnss_speed_acc_mps)
        except (ValueError, SimulatorLinkError) as e:
            raise LinkSetupError(f"--links hil_tcp: {e}") from None

        def report() -> dict:
            sim.close()             # the report is taken once, after the loop: the simulator sees the end
            return {"px4_sim": dict(sim.stats), "px4_sim_link": sim.summary()}

        return LinkSet("hil_tcp", sim, sim, sim.port("imu"), sim.port("sensors"), 0, report, None, sim.close)
    raise ValueError(f"unknown link mapping {mapping!r} (known: {', '.join(MAPPINGS)})")
