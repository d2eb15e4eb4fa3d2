"""The plant a scenario's ``vehicle`` names: :func:`make_plant`.

``c172x`` → :class:`hil.plant.JsbsimPlant` with its
autopilot manoeuvres; ``F450`` → :class:`hil.multirotor.MultirotorPlant` with its setpoints;
``static`` → :class:`hil.plant.StaticPlant`. The factory sits above the plant modules so that
:mod:`hil.multirotor` can build on :mod:`hil.plant` without the plant module importing it back.
"""

from __future__ import annotations

from hil.multirotor import MultirotorPlant, Setpoint
from hil.plant import JsbsimPlant, Manoeuvre, StaticPlant


def make_plant(sc: dict, dt_us: int, seed: int):
    """The plant a validated scenario names (``vehicle``: c172x, F450 or static), not yet started."""
    home = sc["home"]
    ini = sc["initial"]
    vehicle = sc["vehicle"]
    common = dict(home_lat_deg=home["lat_deg"], home_lon_deg=home["lon_deg"], home_alt_m=home["alt_m"], dt_us=dt_us)
    if vehicle == "static":
        return StaticPlant(initial_alt_agl_m=ini.get("alt_agl_m", 0.0), initial_heading_deg=ini.get("heading_deg", 0.0),
                           **common)
    wind = sc.get("wind", {})
    common.update(initial_alt_agl_m=ini["alt_agl_m"], initial_heading_deg=ini.get("heading_deg", 0.0),
                  wind_ned_mps=tuple(wind.get(k, 0.0) for k in ("north_mps", "east_mps", "down_mps")),
                  turbulence=wind.get("turbulence", "none"), seed=seed)
    if vehicle == "F450":
        sps = tuple(Setpoint(m["t_s"], m.get("north_m"), m.get("east_m"), m.get("alt_agl_m"), m.get("yaw_deg"),
                             m.get("yaw_rate_dps")) for m in sc.get("manoeuvre", ()))
        return MultirotorPlant(aircraft="F450", manoeuvres=sps, **common)
    mans = tuple(Manoeuvre(m["t_s"], m.get("heading_deg"), m.get("altitude_ft"), m.get("bank_deg"),
                           m.get("load_factor")) for m in sc.get("manoeuvre", ()))
    return JsbsimPlant(aircraft=vehicle, initial_speed_kts=ini["speed_kts"], manoeuvres=mans, **common)
