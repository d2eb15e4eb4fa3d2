"""``kfsitl run --sensors FILE`` / ``--record-sensors``: the checks of the flags against a recorded stream.

A stream (hil/sensor_stream.py) fixes the scenario, the seed, the link mapping and the duration it was
recorded with: ``--seed``, ``--duration``, ``--links`` and ``--scenario`` may repeat them, and any other
value is a UsageError (exit 2, one line), as is a file that cannot be replayed.
"""

from __future__ import annotations

import math
from pathlib import Path

from tools.cli_common import UsageError

STREAM_FILE = "sensors.npz"


def _same_scenario(a: dict, b: dict) -> bool:
    """Equal as JSON, leaving out the loader's own keys (``_path``: where the file was found)."""
    from hil.sensor_stream import to_json

    def strip(sc):
        return {k: v for k, v in sc.items() if not str(k).startswith("_")}

    return to_json(strip(a)) == to_json(strip(b))


def load_replay(args):
    """The stream of ``--sensors`` checked against the other flags: ``(scenario, seed, stream)``."""
    from hil.scenario import ScenarioError, load_scenario
    from hil.sensor_stream import SensorStreamError, load_stream

    if args.record_sensors:
        raise UsageError("--record-sensors cannot be combined with --sensors (the stream is recorded already)")
    try:
        stream = load_stream(args.sensors)
    except SensorStreamError as e:
        raise UsageError(str(e)) from None
    where = f"the sensor stream {args.sensors!r} was recorded with"
    if args.scenario is not None:
        try:
            sc = load_scenario(args.scenario)
        except ScenarioError as e:
            raise UsageError(str(e)) from None
        if not _same_scenario(sc, stream.scenario):
            raise UsageError(f"--scenario {args.scenario}: {where} scenario {stream.scenario.get('name')!r} "
                             f"{'(a different version of it)' if sc.get('name') == stream.scenario.get('name') else ''}"
                             .rstrip())
    if args.seed is not None and int(args.seed) != stream.seed:
        raise UsageError(f"--seed {args.seed}: {where} seed {stream.seed}")
    if args.duration is not None and not math.isclose(float(args.duration), stream.duration_s, abs_tol=1e-9):
        raise UsageError(f"--duration {args.duration:g}: {where} --duration {stream.duration_s:g}")
    if args.links is not None and args.links != stream.links_mapping:
        raise UsageError(f"--links {args.links}: {where} --links {stream.links_mapping}")
    return stream.scenario, stream.seed, stream


def check_not_cleaned(sensors: str | None, out: Path) -> None:
    """The run removes OUT/sensors.npz first: it must not be the stream it is told to replay."""
    if sensors is None:
        return
    target = Path(out) / STREAM_FILE
    if target.exists() and Path(sensors).resolve() == target.resolve():
        raise UsageError(f"--sensors {sensors!r} is {STREAM_FILE} in the out dir, which the run replaces: "
                         f"choose another --out")
