"""``kfsitl bench sim``: the plant and all sensor models per 1 kHz tick against JSBSim's bare ``run()``.

Cases, each in µs of this process's CPU time per simulated 1 ms tick, median over interleaved
repeats (the host is shared and noisy: CPU time rather than wall time, and interleaving, so that
every case sees the same background load):

- ``jsbsim_run_bare`` (baseline): ``FGFDMExec.run()`` alone on the trimmed c172x, nothing read;
- ``plant_c172x``: :meth:`hil.plant.JsbsimPlant.step_block` in the run's 1000-tick blocks — the
  steps, nine cached property reads per tick and the vectorised tangent-plane truth;
- ``plant_sensors_c172x``: the same plus the IMU, magnetometer, baro and GNSS models of the
  ``default`` profile on every block (what hil/run.py does before the firmware sees anything);
- ``plant_sensors_f450``: the F450 with our 250 Hz controller plus the sensors, against the bare
  F450 ``run()`` (informative; the 15 µs budget is for the c172x tick).

``ratio`` is ``baseline_us / us_per_step`` as in ``kfsitl bench kernels`` (here < 1: our layer on top
of JSBSim costs ``us_per_step − baseline_us``). Target (issue 5): ``plant_sensors_c172x`` ≤ 15 µs.
"""

from __future__ import annotations

import json
import time

import numpy as np

from links.atomic_file import write_text as atomic_text

HOME = dict(home_lat_deg=47.397742, home_lon_deg=8.545594, home_alt_m=488.0)
BLOCK = 1000
TARGET_US = 15.0
QUIET_BARE_US = 9.0   # JSBSim's bare c172x run() on a quiet host (issue 5)


def _clock_ns() -> int:
    """CPU time of this process (ns). On a shared host, wall time mostly measures the other jobs;
    this process's CPU time does not (cache and frequency effects remain). Equal on a quiet host."""
    return time.process_time_ns()


def _plant(vehicle: str):
    if vehicle == "F450":
        from hil.multirotor import MultirotorPlant

        p = MultirotorPlant(**HOME)
    else:
        from hil.plant import JsbsimPlant, Manoeuvre

        p = JsbsimPlant(manoeuvres=[Manoeuvre(2.0, heading_deg=120.0)], **HOME)
    p.start()
    return p


def _suite():
    from hil.run import world_field_ned_gauss
    from hil.sensors import SensorSuite, load_profile

    home = (HOME["home_lat_deg"], HOME["home_lon_deg"], HOME["home_alt_m"])
    return SensorSuite.from_profile(load_profile("default"), 1, home, world_field_ned_gauss(*home))


def _time_bare(plant, n_ticks: int) -> float:
    run = plant.fdm.run
    t0 = _clock_ns()
    for _ in range(n_ticks):
        run()
    return (_clock_ns() - t0) / n_ticks / 1e3


def _time_blocks(plant, suite, n_blocks: int) -> float:
    models = list(suite.models().values()) if suite is not None else []
    t0 = _clock_ns()
    for _ in range(n_blocks):
        tb = plant.step_block(BLOCK)
        for m in models:
            m.emit(tb)
    return (_clock_ns() - t0) / (n_blocks * BLOCK) / 1e3


def bench_sim(quick: bool = False, progress=lambda done, total, sim_s: None) -> list[dict]:
    """The cases (see the module docstring); ``quick`` runs fewer, shorter repeats (smoke test).

    ``progress(done, total, sim_s)``: repetitions measured and the ticks they simulated (s), after each."""
    repeats, n_blocks = (3, 1) if quick else (7, 3)
    # separate plant instances per case: the bare case steps its FDM behind the plant's back
    bare = {v: _plant(v) for v in ("c172x", "F450")}
    plant_only = _plant("c172x")
    with_sensors = {v: (_plant(v), _suite()) for v in ("c172x", "F450")}
    # warm-up: compiles/loads the sensor kernels and fills caches outside the timed region
    for p, s in with_sensors.values():
        _time_blocks(p, s, 1)
    _time_blocks(plant_only, None, 1)
    samples = {k: [] for k in ("bare_c172x", "bare_f450", "plant", "sensors_c172x", "sensors_f450")}
    for i in range(repeats):
        samples["bare_c172x"].append(_time_bare(bare["c172x"], n_blocks * BLOCK))
        samples["plant"].append(_time_blocks(plant_only, None, n_blocks))
        samples["sensors_c172x"].append(_time_blocks(*with_sensors["c172x"], n_blocks))
        samples["bare_f450"].append(_time_bare(bare["F450"], n_blocks * BLOCK))
        samples["sensors_f450"].append(_time_blocks(*with_sensors["F450"], n_blocks))
        progress(i + 1, repeats, (i + 1) * 5 * n_blocks * BLOCK * 1e-3)   # per repetition: 5 cases of n_blocks s
    med = {k: float(np.median(v)) for k, v in samples.items()}

    cases = []

    def case(name, us, baseline=None, baseline_us=None):
        cases.append({"name": name, "mode": "per_call", "states": 0, "us_per_step": us, "baseline": baseline,
                      "baseline_us": baseline_us, "ratio": (baseline_us / us) if baseline_us else None})

    case("jsbsim_run_bare_c172x", med["bare_c172x"])
    case("plant_c172x", med["plant"], "jsbsim run() bare", med["bare_c172x"])
    case("plant_sensors_c172x", med["sensors_c172x"], "jsbsim run() bare", med["bare_c172x"])
    case("jsbsim_run_bare_f450", med["bare_f450"])
    case("plant_sensors_f450", med["sensors_f450"], "jsbsim run() bare (F450)", med["bare_f450"])
    return cases


def print_sim_table(cases: list[dict]) -> None:
    from tools.bench import print_table

    print_table(cases)
    c = next(c for c in cases if c["name"] == "plant_sensors_c172x")
    verdict = "within" if c["us_per_step"] <= TARGET_US else "over"
    over = c["us_per_step"] - c["baseline_us"]
    print(f"plant + sensors (c172x): {c['us_per_step']:.2f} µs per 1 kHz tick, {verdict} the {TARGET_US:.0f} µs "
          f"target; JSBSim alone {c['baseline_us']:.2f} µs here (about {QUIET_BARE_US:.0f} µs on a quiet host), so "
          f"our layer adds {over:.2f} µs (budget {TARGET_US - QUIET_BARE_US:.0f} µs)")


def run_bench_sim(json_path: str | None, quick: bool = False) -> int:
    from tools.progress import ProgressBar, bar_enabled

    with ProgressBar("bench sim", 3 if quick else 7, enabled=bar_enabled(False), unit="repetitions") as bar:
        bar.update(0, sim_s=0.0)
        cases = bench_sim(quick=quick, progress=lambda done, total, sim_s: bar.update(done, sim_s=sim_s))
    print_sim_table(cases)
    if json_path:
        atomic_text(json_path, json.dumps({"cases": cases}, indent=2) + "\n")
    return 0
