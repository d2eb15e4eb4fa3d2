"""Simulated flight battery for BATTERY_STATUS and the SYS_STATUS battery fields.

The model (deterministic, a function of sim time only, no state)
    A ``cells``-S LiPo pack of ``capacity_mah`` drains at a constant ``current_a`` from full at t = 0. The
    charge drawn is ``I·t``; the remaining fraction ``r = 1 − I·t / C`` (clamped at 0, after which the
    current is 0: the pack is flat). The open-circuit cell voltage falls linearly with ``r`` from
    ``cell_full_v`` to ``cell_empty_v``; the terminal voltage subtracts the sag over ``internal_ohm``:
    ``V = cells·(v_empty + (v_full − v_empty)·r) − I·R``. The energy drawn is ``∫ V·I dt``, integrated in
    closed form. Nothing here is measured: the firmware has no power sensor, this only gives ground stations
    a consistent battery to show (documented in the README).

Defaults: 4S, 5000 mAh, 8 A, 4.2 → 3.5 V per cell, 20 mΩ: ~37 min to empty; a 60 s run uses 133 mAh (2.7 %).
"""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2


@dataclass(frozen=True)
class BatteryModel:
    cells: int = 4
    capacity_mah: float = 5000.0
    current_a: float = 8.0
    cell_full_v: float = 4.2
    cell_empty_v: float = 3.5
    internal_ohm: float = 0.02

    def state(self, t_us: int) -> dict:
        """Battery state at sim time ``t_us`` (µs): SI values plus the MAVLink charge state."""
        t_s = max(0, int(t_us)) * 1e-6
        cap_as = self.capacity_mah * 3.6                 # mAh → A·s
        t_empty_s = cap_as / self.current_a
        t_on = min(t_s, t_empty_s)                       # the pack delivers current until it is flat
        current = self.current_a if t_s < t_empty_s else 0.0
        remaining = 1.0 - self.current_a * t_on / cap_as
        dv = self.cell_full_v - self.cell_empty_v
        cell_v = self.cell_empty_v + dv * remaining
        voltage = self.cells * cell_v - current * self.internal_ohm
        # ∫0^t_on I·V dt with V(t) = n·(v_empty + dv·(1 − I t / C)) − I·R
        n, i = self.cells, self.current_a
        energy_j = i * ((n * (self.cell_empty_v + dv) - i * self.internal_ohm) * t_on
                        - n * dv * i * t_on * t_on / (2 * cap_as))
        if remaining > 0.30:
            charge = mavlink2.MAV_BATTERY_CHARGE_STATE_OK
        elif remaining > 0.15:
            charge = mavlink2.MAV_BATTERY_CHARGE_STATE_LOW
        elif remaining > 0.05:
            charge = mavlink2.MAV_BATTERY_CHARGE_STATE_CRITICAL
        else:
            charge = mavlink2.MAV_BATTERY_CHARGE_STATE_EMERGENCY
        return {"voltage_v": voltage, "cell_v": cell_v - current * self.internal_ohm / self.cells,
                "current_a": current, "consumed_mah": self.current_a * t_on / 3.6, "energy_j": energy_j,
                "remaining": remaining, "time_remaining_s": (t_empty_s - t_on) if current else 0.0,
                "charge_state": charge}

    def battery_status(self, t_us: int):
        """BATTERY_STATUS (id 0, the whole vehicle's pack) at sim time ``t_us``."""
        s = self.state(t_us)
        cell_mv = int(round(s["cell_v"] * 1000.0))
        voltages = [cell_mv] * self.cells + [0xFFFF] * (10 - self.cells)     # unused cells: UINT16_MAX
        return mavlink2.MAVLink_battery_status_message(
            0, mavlink2.MAV_BATTERY_FUNCTION_ALL, mavlink2.MAV_BATTERY_TYPE_LIPO, 0x7FFF, voltages,
            int(round(s["current_a"] * 100.0)), int(round(s["consumed_mah"])), int(round(s["energy_j"] / 100.0)),
            int(round(s["remaining"] * 100.0)), int(round(s["time_remaining_s"])), s["charge_state"])
