"""The two consumer ports of a link that carries every sensor (HIL, PX4 TCP, zenoh).

The firmware polls IMU samples in its estimator task and mag / baro / GNSS in its driver task, so a
link carrying all of them hands each task its own view. ``split_port(link, kind)`` gives that view for
``kind`` ``"imu"`` or ``"sensors"``; the link implements ``_take(t_now_us, imu) -> (msgs, arrival_us)``.
Such a link derives from ``SharedLink``, which gives it ``port`` and ``send_block`` (the transmit side's
block call, which the direct IMU wire implements faster), so the harness calls every IMU link alike.
"""

from __future__ import annotations


class SplitPort:
    """One consumer's view of the link: ``receive`` plus ``last_arrival_us`` (same order)."""

    def __init__(self, link, imu: bool):
        self._link = link
        self._imu = imu
        self.name = f"{link.name}/{'imu' if imu else 'sensors'}"
        self.last_arrival_us: list[int] = []

    def receive(self, t_now_us: int) -> list:
        out, self.last_arrival_us = self._link._take(int(t_now_us), self._imu)
        return out


def split_port(link, kind: str) -> SplitPort:
    if kind not in ("imu", "sensors"):
        raise ValueError(f"link {link.name}: ports are 'imu' and 'sensors', got {kind!r}")
    return SplitPort(link, kind == "imu")


class SharedLink:
    """Base of a link that carries every sensor: ``port(kind)`` is its ``SplitPort``, and ``send_block``
    is ``send`` for each (time, message) pair in order, the direct wire's block call for this link."""

    def port(self, kind: str) -> SplitPort:
        return split_port(self, kind)

    def send_block(self, t_send_us: list[int], msgs: list) -> None:
        if len(t_send_us) != len(msgs):
            raise ValueError(f"link {self.name}: {len(t_send_us)} times for {len(msgs)} messages")
        send = self.send
        for t, m in zip(t_send_us, msgs, strict=True):
            send(t, m)
