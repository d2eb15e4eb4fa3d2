"""JSBSim flight-dynamics plant (in-process, fixed 1 kHz step) producing tangent-plane truth blocks.

Frames and conventions (DESIGN §2, §6): the navigation frame is a *fixed* tangent-plane NED whose
origin is the geodetic home ``(home_lat_deg, home_lon_deg, home_alt_m)`` on the WGS84 ellipsoid;
``home_alt_m`` is the ground level (JSBSim's flat terrain is placed there). Body frame FRD.
Quaternions Hamilton ``[w, x, y, z]``, ``q_nb`` body -> NED. Times are integer µs; sample ``k`` of
the run is at ``t = k · dt_us`` (``k = 0`` is the trimmed initial state, never part of a block).

How the truth is built (per block, vectorised; the per-tick Python work is ``fdm.run()`` plus nine
cached property-node reads):

- JSBSim reports attitude (``attitude/{phi,theta,psi}-rad``) and Earth-relative velocity
  (``velocities/v-{north,east,down}-fps``) in the *local* NED at the aircraft's current position
  (geodetic-latitude aligned; checked against ``FGPropagate.get_Tec2b/get_Tl2b`` for jsbsim 1.3.3).
  Both are rotated into the home frame, ``R_n0_b = R_n0_nk · R_nk_b``, with pymap3d's vector
  rotations (``enu2ecefv`` then ``ecef2nedv``): no hand-written geodesy.
- Position is ``pymap3d.geodetic2ned`` of JSBSim's geodetic ``position/lat-geod-deg``,
  ``position/long-gc-deg`` (longitude has no geodetic/geocentric distinction) and
  ``position/geod-alt-ft`` (height above the WGS84 ellipsoid; JSBSim has no geoid, and its
  ``h-sl-ft`` is a slightly different radius-based height, so it is not used).
- Body rate and specific force are derived kinematically from that trajectory with constant
  gravity (``hil.truth.derive_rate_and_specific_force``). JSBSim's own accelerometer-like outputs
  include Earth rate, Coriolis and its gravity model, which the estimator's world does not have.

Autopilot (``c172x`` only; the aircraft file's ``c172ap.xml``): ``ap/heading_hold`` and
``ap/altitude_hold`` (1 = engaged), ``ap/heading_setpoint`` in *true* degrees and
``ap/altitude_setpoint`` in **feet above ground level** (its altitude channel subtracts
``position/h-agl-ft``, not ``h-sl-ft``). The heading channel clips the heading error to ±30° and
commands bank = error (rad), so a large heading change is flown as a coordinated ~30° bank turn.
Steeper manoeuvres (``Manoeuvre.bank_deg`` / ``load_factor``) switch the matching hold off and are
flown by :class:`hil.controller.BankLoadController` at 250 Hz until a later heading / altitude
setpoint hands the axis back. Other vehicles: :mod:`hil.multirotor` (F450) and
:class:`StaticPlant` (no JSBSim); :func:`hil.vehicle.make_plant` picks one from a scenario.

JSBSim side effects handled here: ``c172x.xml`` declares a CSV output (``JSBout172B.csv``) that JSBSim
creates in the working directory at ``run_ic()`` even after ``disable_output()``; outputs are
redirected to ``os.devnull`` and disabled. The console banner and load messages are routed to the
``kfsitl.jsbsim`` Python logger (warnings and errors stay visible there) instead of stdout.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import sys
from dataclasses import dataclass

import jsbsim
import numpy as np
import pymap3d

from hil.controller import BankLoadController
from hil.truth import (
    G_N_MPS2,
    TruthBlock,
    _derive_cm,
    _make_continuous_cm,
    _qmul_cm,
    _quat_from_euler,
    _rotmat_to_quat,
    quat_rotate_inv,
)

FT_M = 0.3048  # international foot, exact
# turbulence level → (wind speed at 20 ft AGL in ft/s, MIL-F-8785C severity index)
TURBULENCE = {"none": (0.0, 0), "light": (15.0, 3), "moderate": (30.0, 4)}

# Order of the per-tick reads; the columns of the raw (n, 9) block buffer.
_READ_PROPS = (
    "attitude/phi-rad",
    "attitude/theta-rad",
    "attitude/psi-rad",
    "velocities/v-north-fps",
    "velocities/v-east-fps",
    "velocities/v-down-fps",
    "position/lat-geod-deg",
    "position/long-gc-deg",
    "position/geod-alt-ft",
)
_AP_PROPS = ("ap/heading_hold", "ap/altitude_hold", "ap/heading_setpoint", "ap/altitude_setpoint")
# Our controllers act every CONTROL_EVERY_TICKS plant ticks (250 Hz at 1 kHz): a flight
# controller's outer-loop rate; the F450's own rate loop still runs at every JSBSim step.
CONTROL_EVERY_TICKS = 4

_WGS84 = pymap3d.Ellipsoid.from_name("wgs84")
_log = logging.getLogger("kfsitl.jsbsim")


@dataclass(frozen=True)
class Manoeuvre:
    """Autopilot setpoints applied from ``t_s`` on (sim seconds since the trimmed start).

    ``heading_deg``: true heading setpoint in degrees (any value; wrapped to [0, 360)).
    ``altitude_ft``: altitude setpoint in feet above ground level, i.e. above ``home_alt_m``
    (what the c172x autopilot holds). ``None`` keeps the current setpoint.

    ``bank_deg`` (positive right wing down) hands the roll axis from the heading hold to our bank
    hold (:class:`hil.controller.BankLoadController`); a later ``heading_deg`` hands it back.
    ``load_factor`` (g, 1 in level flight) likewise replaces the altitude hold with our
    load-factor hold on the elevator until a later ``altitude_ft``.
    """

    t_s: float
    heading_deg: float | None = None
    altitude_ft: float | None = None
    bank_deg: float | None = None
    load_factor: float | None = None


class _JsbsimLogBridge(jsbsim.FGLogger):
    """Collects a JSBSim log record and hands it to Python ``logging`` instead of stdout."""

    _LEVELS = {
        jsbsim.LogLevel.BULK: logging.DEBUG,
        jsbsim.LogLevel.DEBUG: logging.DEBUG,
        jsbsim.LogLevel.INFO: logging.DEBUG,  # startup chatter: not for the user's console
        jsbsim.LogLevel.WARN: logging.WARNING,
        jsbsim.LogLevel.ERROR: logging.ERROR,
        jsbsim.LogLevel.FATAL: logging.CRITICAL,
        jsbsim.LogLevel.STDOUT: logging.DEBUG,
    }

    def __init__(self):
        super().__init__()
        self._level = logging.DEBUG
        self._parts: list[str] = []

    def set_level(self, level):
        self._level = self._LEVELS.get(level, logging.DEBUG)
        self._parts = []

    def file_location(self, filename, line):
        self._parts.append(f"{filename}:{line}: ")

    def message(self, message):
        self._parts.append(message)

    def format(self, format):  # colours and emphasis are meaningless in a log record
        pass

    def flush(self):
        text = "".join(self._parts).strip()
        self._parts = []
        if text:
            _log.log(self._level, "%s", text)


@contextlib.contextmanager
def _jsbsim_quiet(bridge: _JsbsimLogBridge, set_env: bool = False):
    """Route JSBSim's (thread-wide) logger to ``bridge`` while inside, then restore the previous one.

    ``set_env`` also sets ``JSBSIM_DEBUG=0``, which the ``FGFDMExec`` constructor reads (its banner
    and initial debug level), for the construction only.
    """
    prev_logger = jsbsim.get_logger()
    prev_env = os.environ.get("JSBSIM_DEBUG")
    if set_env:
        os.environ["JSBSIM_DEBUG"] = "0"
    jsbsim.set_logger(bridge)
    try:
        yield
    finally:
        jsbsim.set_logger(prev_logger)
        if set_env:
            if prev_env is None:
                os.environ.pop("JSBSIM_DEBUG", None)
            else:
                os.environ["JSBSIM_DEBUG"] = prev_env


@contextlib.contextmanager
def _stderr_to_log():
    """Capture what C++ writes straight to fd 2 (bypassing JSBSim's logger) into the debug log.

    The F450 model's loader writes a config-version notice and "Failed to tie property" lines with
    ``std::cerr``; they are harmless for this package's own aircraft and must not reach the console.
    """
    import tempfile

    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            text = tmp.read().decode(errors="replace").strip()
            if text:
                _log.debug("%s", text)


class InProcessPlant:
    """What the harness asks of every plant beside ``step_block`` (``hil.plant_worker.PlantWorker`` has the
    same): a plant stepped in this process has nothing to wait for or to close, and its stepping time is in
    the loop's own layers, so its ``step_ns`` (a worker's host time on its own core) stays 0."""

    step_ns = 0

    def wait_started(self) -> None:
        """Nothing to wait for: the model was loaded and trimmed in ``start``."""

    def close(self) -> None:
        """Nothing to release."""


class JsbsimPlant(InProcessPlant):
    """JSBSim aircraft stepped at ``dt_us``, emitting :class:`~hil.truth.TruthBlock` s in the home NED.

    Usage::

        plant = JsbsimPlant(manoeuvres=[Manoeuvre(t_s=2.0, heading_deg=120.0)])
        plant.start()                 # trimmed, autopilot holding heading and altitude, t = 0
        blk = plant.step_block(1000)  # samples at t = 1000, 2000, ..., 1_000_000 µs
        blk2 = plant.step_block(1000) # continues at 1_001_000 µs; its first omega/f use blk's last

    ``initial_heading_deg`` is true heading; ``initial_speed_kts`` is true airspeed (no wind, so
    also the ground speed); the aircraft starts wings level, ``initial_alt_agl_m`` above home.
    """

    def __init__(
        self,
        aircraft="c172x",
        home_lat_deg=47.397742,
        home_lon_deg=8.545594,
        home_alt_m=488.0,
        initial_alt_agl_m=300.0,
        initial_speed_kts=100.0,
        initial_heading_deg=0.0,
        manoeuvres=(),
        dt_us=1000,
        wind_ned_mps=(0.0, 0.0, 0.0),
        turbulence="none",
        seed=1,
    ):
        if int(dt_us) != dt_us or dt_us <= 0:
            raise ValueError(f"dt_us must be a positive integer number of microseconds, got {dt_us!r}")
        self.aircraft = str(aircraft)
        self.home_lat_deg = float(home_lat_deg)
        self.home_lon_deg = float(home_lon_deg)
        self.home_alt_m = float(home_alt_m)
        self.initial_alt_agl_m = float(initial_alt_agl_m)
        self.initial_speed_kts = float(initial_speed_kts)
        self.initial_heading_deg = float(initial_heading_deg)
        self.dt_us = int(dt_us)
        self.wind_ned_mps = tuple(float(w) for w in wind_ned_mps)
        if turbulence not in TURBULENCE:
            raise ValueError(f"turbulence must be one of {', '.join(TURBULENCE)}, got {turbulence!r}")
        self.turbulence = turbulence
        self.seed = int(seed)
        # Stable sort: manoeuvres sharing a t_s apply in the order given (later ones win).
        self.manoeuvres = tuple(sorted(manoeuvres, key=lambda m: m.t_s))
        # Tick index (k) from which each manoeuvre applies: the first k with k·dt_us >= t_s.
        self._man_ticks = [max(0, math.ceil(round(m.t_s * 1e6) / self.dt_us)) for m in self.manoeuvres]
        self._next_man = 0
        self._fdm = None
        self._tick = 0
        self._log_bridge = _JsbsimLogBridge()
        self._initial: TruthBlock | None = None
        self._prev = None  # (t_us, q_nb (4,), v_ned_mps (3,)) of the last produced sample

    # ------------------------------------------------------------------------------------------
    @property
    def t_us(self) -> int:
        """Time of the last produced sample (0 right after :meth:`start`)."""
        return self._tick * self.dt_us

    @property
    def fdm(self):
        """The underlying ``jsbsim.FGFDMExec`` (for reading extra properties; do not step it)."""
        return self._fdm

    @property
    def initial_truth(self) -> TruthBlock:
        """The trimmed state at t = 0 as a one-sample block.

        Its ``omega_b_rps`` / ``f_b_mps2`` describe no interval; they hold the steady-trim values
        ``0`` and ``R(q)ᵀ(−g_n)``.
        """
        self._require_started()
        return self._initial

    # ------------------------------------------------------------------------------------------
    def start(self) -> None:
        """Load the model, set and run the ICs, start the engine, trim, engage the autopilot."""
        if self._fdm is not None:
            raise RuntimeError("JsbsimPlant.start() called twice")
        with _jsbsim_quiet(self._log_bridge, set_env=True):
            fdm = jsbsim.FGFDMExec(None)  # None: the aircraft/engine/systems shipped in the wheel
            fdm.set_debug_level(0)
            with _stderr_to_log():
                loaded = fdm.load_model(self.aircraft)
            if not loaded:
                raise RuntimeError(f"JSBSim could not load aircraft {self.aircraft!r}")
            # The aircraft file may declare data outputs (c172x: a CSV at 10 Hz in the cwd).
            n_out = 0
            while fdm.set_output_filename(n_out, os.devnull):
                n_out += 1
            fdm.disable_output()
            fdm.set_dt(self.dt_us * 1e-6)

            # Terrain first, then height above it: JSBSim derives h-sl from h-agl + terrain, so the
            # aircraft sits exactly initial_alt_agl_m above the home ground level (ellipsoidal).
            fdm["ic/lat-geod-deg"] = self.home_lat_deg
            fdm["ic/long-gc-deg"] = self.home_lon_deg
            fdm["ic/terrain-elevation-ft"] = self.home_alt_m / FT_M
            fdm["ic/h-agl-ft"] = self.initial_alt_agl_m / FT_M
            fdm["ic/vt-kts"] = self.initial_speed_kts
            fdm["ic/psi-true-deg"] = self.initial_heading_deg
            # JSBSim's own random stream (turbulence) is seeded from the scenario seed
            fdm["simulation/randomseed"] = self.seed % (2**31)

            self._before_ic(fdm)
            if not fdm.run_ic():
                raise RuntimeError("JSBSim run_ic() failed")
            self._after_ic(fdm)

        pm = fdm.get_property_manager()
        nodes = []
        for name in _READ_PROPS:
            node = pm.get_node(name)
            if node is None:
                raise RuntimeError(f"JSBSim property {name!r} not found")
            nodes.append(node)
        # Bound methods: one attribute lookup less per read on the hot path.
        self._getters = tuple(node.get_double_value for node in nodes)
        self._fdm = fdm
        self._engage(fdm)
        # the steady wind (NED) starts after the trim, which JSBSim does in still air; the
        # autopilot then holds heading, so the aircraft drifts and course differs from heading
        for axis, w in zip(("north", "east", "down"), self.wind_ned_mps, strict=True):
            fdm[f"atmosphere/wind-{axis}-fps"] = w / FT_M
        if self.turbulence != "none":
            # Dryden (MIL-F-8785C) turbulence, switched on after the trim it would upset
            speed_fps, severity = TURBULENCE[self.turbulence]
            fdm["atmosphere/turb-type"] = 3
            fdm["atmosphere/turbulence/milspec/windspeed_at_20ft_AGL-fps"] = speed_fps
            fdm["atmosphere/turbulence/milspec/severity"] = severity

        raw = np.array([[g() for g in self._getters]])
        qc, vc, pc, lat, lon, alt = self._convert(raw, q_prev=None)
        q0 = np.ascontiguousarray(qc.T)
        self._initial = TruthBlock(
            t_us=np.zeros(1, dtype=np.int64),
            q_nb=q0,
            v_ned_mps=np.ascontiguousarray(vc.T),
            p_ned_m=np.ascontiguousarray(pc.T),
            omega_b_rps=np.zeros((1, 3)),
            f_b_mps2=quat_rotate_inv(q0, -G_N_MPS2[None, :]),
            lat_deg=lat,
            lon_deg=lon,
            alt_m=alt,
        )
        # The sample the next block starts from: (t_us, q_nb (4,), v_ned_mps (3,)).
        self._prev = (0, q0[0].copy(), self._initial.v_ned_mps[0].copy())

    # ---- vehicle hooks (the c172x here; hil.multirotor overrides them for the F450) ----------
    def _before_ic(self, fdm) -> None:
        """Fixed-wing ICs and autopilot setpoints, set before ``run_ic()``."""
        fdm["ic/phi-deg"] = 0.0
        fdm["ic/gamma-deg"] = 0.0
        # Setpoints before run_ic/trim: the autopilot's filters (e.g. fcs/alt-error-lag) run
        # during the trim iterations even with the holds off. Left at 0 they charge up to the
        # clipped -100 ft error and, on engagement, command a 0.3 g push-over and a 5 m sink.
        fdm["ap/heading_setpoint"] = self.initial_heading_deg % 360.0
        fdm["ap/altitude_setpoint"] = self.initial_alt_agl_m / FT_M

    def _after_ic(self, fdm) -> None:
        """Start the engine and trim (still inside the quiet-logging context)."""
        fdm["propulsion/set-running"] = -1  # all engines
        try:
            fdm["simulation/do_simple_trim"] = 1  # full trim (tFull) in the air
        except jsbsim.TrimFailureError as exc:
            raise RuntimeError(
                f"JSBSim could not trim {self.aircraft} at {self.initial_speed_kts} kt, "
                f"{self.initial_alt_agl_m} m AGL: {exc}"
            ) from exc

    def _engage(self, fdm) -> None:
        """Engage the c172x autopilot after the trim and set up our bank / load-factor controller."""
        pm = fdm.get_property_manager()
        self._ap_nodes = {}
        for name in _AP_PROPS:
            node = pm.get_node(name)
            if node is None:
                raise RuntimeError(
                    f"aircraft {self.aircraft!r} has no {name!r}: the heading/altitude autopilot "
                    "used here is the c172x one"
                )
            self._ap_nodes[name] = node
        # Engage only after the trim (engaged, the autopilot would fight the trim's own controls);
        # it then holds the initial heading and altitude until a manoeuvre says otherwise.
        self._ap_nodes["ap/heading_hold"].set_double_value(1.0)
        self._ap_nodes["ap/altitude_hold"].set_double_value(1.0)
        self._bank_load = BankLoadController(pm, self.dt_us * 1e-6 * CONTROL_EVERY_TICKS)

    def _control(self) -> None:
        """Per control period (every ``CONTROL_EVERY_TICKS`` ticks) while a controller is active."""
        self._bank_load.update()

    def _control_active(self) -> bool:
        return self._bank_load.active

    def _require_started(self):
        if self._fdm is None:
            raise RuntimeError("JsbsimPlant.start() has not been called")

    def _apply_manoeuvre(self, m: Manoeuvre) -> None:
        bl = self._bank_load
        if m.bank_deg is not None:  # our bank hold replaces the heading hold
            self._ap_nodes["ap/heading_hold"].set_double_value(0.0)
            bl.set_bank(math.radians(m.bank_deg))
        if m.heading_deg is not None:
            bl.set_bank(None)
            self._ap_nodes["ap/heading_setpoint"].set_double_value(float(m.heading_deg) % 360.0)
            self._ap_nodes["ap/heading_hold"].set_double_value(1.0)
        if m.load_factor is not None:  # our load-factor hold replaces the altitude hold
            self._ap_nodes["ap/altitude_hold"].set_double_value(0.0)
            bl.set_load_factor(float(m.load_factor))
        if m.altitude_ft is not None:
            bl.set_load_factor(None)
            self._ap_nodes["ap/altitude_setpoint"].set_double_value(float(m.altitude_ft))
            self._ap_nodes["ap/altitude_hold"].set_double_value(1.0)

    # ------------------------------------------------------------------------------------------
    def step_block(self, n: int) -> TruthBlock:
        """Step JSBSim ``n`` times and return the truth of those ``n`` new samples.

        Manoeuvres are applied before the step that starts at the first tick with ``t >= t_s``.
        Blocks chain: times continue from :attr:`t_us`, and the first sample's ``omega``/``f``
        use the last sample of the previous block (or the trimmed state at t = 0).
        """
        self._require_started()
        n = int(n)
        if n < 0:
            raise ValueError(f"step_block(n) needs n >= 0, got {n}")
        rows: list[tuple] = []
        append = rows.append
        run = self._fdm.run
        g0, g1, g2, g3, g4, g5, g6, g7, g8 = self._getters
        tick0 = self._tick
        end = tick0 + n
        tick = tick0
        with _jsbsim_quiet(self._log_bridge):
            while tick < end:
                # Apply every manoeuvre due at this tick, then run untouched up to the next one.
                while self._next_man < len(self._man_ticks) and self._man_ticks[self._next_man] <= tick:
                    self._apply_manoeuvre(self.manoeuvres[self._next_man])
                    self._next_man += 1
                stop = end
                if self._next_man < len(self._man_ticks):
                    stop = min(end, self._man_ticks[self._next_man])
                if self._control_active():
                    # a controller of ours flies: it acts before every CONTROL_EVERY_TICKS-th step
                    control = self._control
                    for k in range(tick, stop):
                        if k % CONTROL_EVERY_TICKS == 0:
                            control()
                        if not run():
                            raise RuntimeError(f"JSBSim stopped at t = {self.t_us} us")
                        append((g0(), g1(), g2(), g3(), g4(), g5(), g6(), g7(), g8()))
                else:
                    for _ in range(stop - tick):
                        if not run():
                            raise RuntimeError(f"JSBSim stopped at t = {self.t_us} us")
                        append((g0(), g1(), g2(), g3(), g4(), g5(), g6(), g7(), g8()))
                tick = stop
                self._tick = tick  # keeps t_us right in the error message above, and after

        t_us = np.arange(tick0 + 1, end + 1, dtype=np.int64) * self.dt_us
        raw = np.array(rows, dtype=np.float64).reshape(n, len(_READ_PROPS))
        t_prev, q_prev, v_prev = self._prev
        qc, vc, pc, lat, lon, alt = self._convert(raw, q_prev=q_prev)
        omega_c, f_c = _derive_cm(t_us, qc, vc, t_prev, q_prev, v_prev)
        if n:
            self._prev = (int(t_us[-1]), qc[:, -1].copy(), vc[:, -1].copy())
        # Row-major (n, k) outputs: one contiguous copy of each transpose.
        return TruthBlock(
            t_us=t_us,
            q_nb=np.ascontiguousarray(qc.T),
            v_ned_mps=np.ascontiguousarray(vc.T),
            p_ned_m=np.ascontiguousarray(pc.T),
            omega_b_rps=np.ascontiguousarray(omega_c.T),
            f_b_mps2=np.ascontiguousarray(f_c.T),
            lat_deg=lat,
            lon_deg=lon,
            alt_m=alt,
        )

    # ------------------------------------------------------------------------------------------
    def _convert(self, raw: np.ndarray, q_prev):
        """Raw JSBSim rows ``(n, 9)`` -> home-frame truth, component-major.

        Returns ``q (4,n)``, ``v_ned_mps (3,n)``, ``p_ned_m (3,n)``, ``lat_deg, lon_deg, alt_m (n,)``.
        (At ~100-row blocks NumPy's per-call overhead dominates, hence few, wide calls.)
        """
        n = raw.shape[0]
        cols = np.ascontiguousarray(raw.T)  # (9, n): one contiguous row per quantity
        lat, lon = cols[6], cols[7]
        alt = cols[8] * FT_M
        lat0, lon0 = self.home_lat_deg, self.home_lon_deg

        # One pymap3d pass rotates from the local NED at (lat_k, lon_k) to the home NED: the local
        # N, E, D unit vectors (giving the columns of R_n0_nk) and the velocity, as (4, n) arrays
        # [N-axis, E-axis, D-axis, v] that broadcast against lat/lon (n,).
        vec = np.zeros((3, 4, n))  # [ned component, which vector, sample]
        vec[0, 0] = vec[1, 1] = vec[2, 2] = 1.0
        vec[:, 3] = cols[3:6] * FT_M
        x, y, z = pymap3d.enu2ecefv(vec[1], vec[0], -vec[2], lat, lon)
        rn, re, rd = pymap3d.ecef2nedv(x, y, z, lat0, lon0)
        # r[i][j] = R_n0_nk[i, j]: component i (N, E, D of the home frame) of local axis j.
        r = [[comp[j] for j in range(3)] for comp in (rn, re, rd)]
        q_n0_nk = _rotmat_to_quat(r)  # near identity over a flight: the well-conditioned trace branch
        q_nk_b = np.stack(_quat_from_euler(cols[0], cols[1], cols[2]))
        qc = _make_continuous_cm(_qmul_cm(np.stack(q_n0_nk), q_nk_b), q_prev)  # R_n0_b = R_n0_nk · R_nk_b
        vc = np.stack((rn[3], re[3], rd[3]))

        pc = np.stack(pymap3d.geodetic2ned(lat, lon, alt, lat0, lon0, self.home_alt_m, ell=_WGS84, deg=True))
        return qc, vc, pc, lat, lon, alt


class StaticPlant(InProcessPlant):
    """A vehicle at rest on the ground at home: no JSBSim, the truth is constant by construction.

    For the ``static`` scenario (Allan-variance style recordings through the whole pipeline):
    position ``(0, 0, −alt_agl_m)`` in the home NED, zero velocity and rate, level attitude at
    ``heading_deg``, specific force ``R(q)ᵀ(−g_n)``. Same interface as :class:`JsbsimPlant`.
    """

    def __init__(self, home_lat_deg, home_lon_deg, home_alt_m, initial_alt_agl_m=0.0, initial_heading_deg=0.0,
                 dt_us=1000):
        if int(dt_us) != dt_us or dt_us <= 0:
            raise ValueError(f"dt_us must be a positive integer number of microseconds, got {dt_us!r}")
        self.dt_us = int(dt_us)
        self.home = (float(home_lat_deg), float(home_lon_deg), float(home_alt_m))
        self.alt_agl_m = float(initial_alt_agl_m)
        psi = math.radians(float(initial_heading_deg))
        self._q = np.array([math.cos(psi / 2.0), 0.0, 0.0, math.sin(psi / 2.0)])
        self._tick = 0
        self._initial: TruthBlock | None = None

    @property
    def t_us(self) -> int:
        return self._tick * self.dt_us

    @property
    def initial_truth(self) -> TruthBlock:
        if self._initial is None:
            raise RuntimeError("StaticPlant.start() has not been called")
        return self._initial

    def start(self) -> None:
        if self._initial is not None:
            raise RuntimeError("StaticPlant.start() called twice")
        self._initial = self._block(np.zeros(1, dtype=np.int64))

    def _block(self, t_us: np.ndarray) -> TruthBlock:
        n = t_us.shape[0]
        q = np.broadcast_to(self._q, (n, 4)).copy()
        p = np.zeros((n, 3))
        p[:, 2] = -self.alt_agl_m
        lat, lon, h = self.home
        return TruthBlock(t_us=t_us, q_nb=q, v_ned_mps=np.zeros((n, 3)), p_ned_m=p, omega_b_rps=np.zeros((n, 3)),
                          f_b_mps2=quat_rotate_inv(q, np.broadcast_to(-G_N_MPS2, (n, 3))),
                          lat_deg=np.full(n, lat), lon_deg=np.full(n, lon), alt_m=np.full(n, h + self.alt_agl_m))

    def step_block(self, n: int) -> TruthBlock:
        if self._initial is None:
            raise RuntimeError("StaticPlant.start() has not been called")
        n = int(n)
        if n < 0:
            raise ValueError(f"step_block(n) needs n >= 0, got {n}")
        t_us = np.arange(self._tick + 1, self._tick + n + 1, dtype=np.int64) * self.dt_us
        self._tick += n
        return self._block(t_us)
