"""A campaign's spec: scenarios × filters × seeds × a grid of firmware overrides × dtypes, validated.

Spec file (TOML; every key checked like a scenario's, an unknown key or a bad value raises
``CampaignSpecError`` with one line naming the file and the key)::

    name = "filters-on-cruise"          # optional (default: the file's stem)
    description = "..."                 # optional
    scenarios = ["cruise", "my.toml"]   # built-in names or scenario files (relative to the spec's folder)
    filters = ["eskf", "inekf"]         # kfsitl run --filter names
    seeds = "1-30"                      # "1-30", "1,4,7-9", or an array of integers
    dtypes = ["float64"]                # optional (default: ["float64"])
    duration_s = 60                     # optional (default: each scenario's own duration)

    [overrides]                         # optional: a grid of firmware-parameter overrides (the firmware
    gnss_delay_ms = [120, 200]          # [firmware] table's names), one array of values per name;
    gyro_noise_scale = [1.0, 3.0]       # every combination is one grid point (here 4)

The expansion (:func:`expand`) gives one :class:`Task` per (scenario, overrides, seed) in that order:
a task runs the plant once and feeds the recorded stream to every filter × dtype (tools/campaign_task.py).
Each run has a key (:func:`run_key`): the code version, the scenario file's hash, the seed, the filter,
the overrides, the dtype and the duration; ``--resume`` skips runs whose result exists under it.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

MAX_SEEDS = 100_000
MAX_RUNS = 1_000_000
DTYPES = ("float32", "float64")
TOP_KEYS = ("name", "description", "scenarios", "filters", "seeds", "dtypes", "duration_s", "overrides")


class CampaignSpecError(ValueError):
    """A spec (file or flags) that cannot be run; ``str`` is one line."""


@dataclass(frozen=True)
class ScenarioRef:
    """One scenario of the campaign: its name, the loaded dict and the hash of its file's bytes."""

    name: str
    source: str          # what the user wrote (a name or a path)
    scenario: dict
    file_sha256: str


@dataclass
class CampaignSpec:
    name: str
    scenarios: list[ScenarioRef]
    filters: list[str]
    seeds: list[int]
    dtypes: list[str] = field(default_factory=lambda: ["float64"])
    duration_s: float | None = None
    overrides: dict = field(default_factory=dict)     # name -> list of values (the grid's axes)
    description: str = ""

    def grid(self) -> list[dict]:
        """Every combination of the override axes ([{}] without overrides), in the spec's order."""
        if not self.overrides:
            return [{}]
        names = list(self.overrides)
        return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*self.overrides.values())]

    def n_runs(self) -> int:
        return len(self.scenarios) * len(self.grid()) * len(self.seeds) * len(self.filters) * len(self.dtypes)

    def describe(self) -> dict:
        """The resolved spec as plain JSON (campaign.json ``spec``)."""
        return {"name": self.name, "description": self.description,
                "scenarios": [{"name": s.name, "source": s.source, "file_sha256": s.file_sha256}
                              for s in self.scenarios],
                "filters": self.filters, "seeds": self.seeds, "dtypes": self.dtypes, "duration_s": self.duration_s,
                "overrides": self.overrides, "runs": self.n_runs()}


@dataclass(frozen=True)
class Task:
    """One (scenario, overrides, seed): the plant runs once, every (filter, dtype) replays its stream."""

    index: int
    scenario: ScenarioRef
    seed: int
    overrides: dict
    runs: tuple          # ((filter, dtype, key), ...) in the spec's order
    duration_s: float | None


def parse_seeds(text, where: str = "--seeds") -> list[int]:
    """``"1-30"``, ``"1,4,7-9"`` or a list of ints → the seeds in order; duplicates and bad syntax raise."""
    if isinstance(text, list):
        items = text
        if not items or any(isinstance(v, bool) or not isinstance(v, int) for v in items):
            raise CampaignSpecError(f"{where}: expected a non-empty array of integers, got {text!r}")
        seeds = [int(v) for v in items]
    elif isinstance(text, str):
        seeds = []
        for part in text.split(","):
            part = part.strip()
            lo, sep, hi = part.partition("-")
            try:
                a = int(lo)
                b = int(hi) if sep else a
            except ValueError:
                raise CampaignSpecError(f"{where}: bad seed list {text!r} (expected e.g. 1-30 or 1,4,7-9)") from None
            if b < a:
                raise CampaignSpecError(f"{where}: bad seed range {part!r} (the end is before the start)")
            if b - a + 1 + len(seeds) > MAX_SEEDS:
                raise CampaignSpecError(f"{where}: more than {MAX_SEEDS} seeds")
            seeds.extend(range(a, b + 1))
    else:
        raise CampaignSpecError(f"{where}: expected a string such as \"1-30\" or an array of integers, got {text!r}")
    for s in seeds:
        if s < 0 or s >= 2**63:
            raise CampaignSpecError(f"{where}: seed {s} is out of range [0, 2^63)")
    dup = sorted({s for s in seeds if seeds.count(s) > 1}) if len(set(seeds)) != len(seeds) else []
    if dup:
        raise CampaignSpecError(f"{where}: seed {dup[0]} is given twice")
    return seeds


def _names(val, key: str, where: str, allowed=None) -> list[str]:
    if not isinstance(val, list) or not val or not all(isinstance(v, str) and v for v in val):
        raise CampaignSpecError(f"{where}: '{key}' must be a non-empty array of strings, got {val!r}")
    if len(set(val)) != len(val):
        raise CampaignSpecError(f"{where}: '{key}' names {next(v for v in val if val.count(v) > 1)!r} twice")
    if allowed is not None:
        for v in val:
            if v not in allowed:
                raise CampaignSpecError(f"{where}: '{key}': unknown {key[:-1]} {v!r} (known: {', '.join(allowed)})")
    return list(val)


def load_scenario_ref(text: str, base: Path | None, where: str) -> ScenarioRef:
    """A scenario by name or file (a relative file is looked up beside the spec first)."""
    from hil.scenario import ScenarioError, load_scenario

    arg = text
    if base is not None and text.endswith(".toml") and not Path(text).is_absolute() and (base / text).is_file():
        arg = str(base / text)
    try:
        sc = load_scenario(arg)
    except ScenarioError as e:
        raise CampaignSpecError(f"{where}: {e}") from None
    data = Path(sc["_path"]).read_bytes()
    return ScenarioRef(sc["name"], text, sc, hashlib.sha256(data).hexdigest())


def _overrides(val, where: str) -> dict:
    if not isinstance(val, dict):
        raise CampaignSpecError(f"{where}: 'overrides' must be a table of name = [values]")
    out = {}
    for name, values in val.items():
        if not isinstance(values, list):
            values = [values]
        if not values or any(isinstance(v, (bool, dict, list)) or not isinstance(v, (int, float, str)) for v in values):
            raise CampaignSpecError(f"{where}: 'overrides.{name}' must be an array of numbers or strings, "
                                    f"got {val[name]!r}")
        out[str(name)] = list(values)
    return out


def _check_override_names(overrides: dict, where: str) -> None:
    """Override names are the firmware's tunables ([firmware] keys, firmware_sim/tuning.py): an unknown one is a
    spec error. Their values are the firmware's to judge: a value it rejects fails that run, not the campaign."""
    from firmware_sim.tuning import BY_KEY

    for name in overrides:
        if name not in BY_KEY:
            raise CampaignSpecError(f"{where}: unknown override {name!r} (known: {', '.join(sorted(BY_KEY))})")


def _duration(val, where: str) -> float | None:
    if val is None:
        return None
    if isinstance(val, bool) or not isinstance(val, (int, float)) or not (0.1 <= val <= 36000.0):
        raise CampaignSpecError(f"{where}: 'duration_s' must be a number in [0.1, 36000], got {val!r}")
    return float(val)


def build_spec(data: dict, where: str, base: Path | None, default_name: str) -> CampaignSpec:
    """A validated spec from a TOML-like dict (a file's content, or the shorthand flags)."""
    from firmware_sim.estimator_task import FILTERS

    for key in data:
        if key not in TOP_KEYS:
            raise CampaignSpecError(f"{where}: unknown key '{key}' (allowed: {', '.join(TOP_KEYS)})")
    for key in ("scenarios", "filters", "seeds"):
        if key not in data:
            raise CampaignSpecError(f"{where}: missing key '{key}'")
    for key in ("name", "description"):
        if key in data and not isinstance(data[key], str):
            raise CampaignSpecError(f"{where}: '{key}' must be a string, got {data[key]!r}")
    scen = [load_scenario_ref(s, base, where) for s in _names(data["scenarios"], "scenarios", where)]
    names = [s.name for s in scen]
    if len(set(names)) != len(names):
        raise CampaignSpecError(f"{where}: 'scenarios': two scenarios are named "
                                f"{next(n for n in names if names.count(n) > 1)!r}")
    spec = CampaignSpec(
        name=data.get("name", default_name), scenarios=scen,
        filters=_names(data["filters"], "filters", where, list(FILTERS)),
        seeds=parse_seeds(data["seeds"], f"{where}: 'seeds'"),
        dtypes=_names(data.get("dtypes", ["float64"]), "dtypes", where, list(DTYPES)),
        duration_s=_duration(data.get("duration_s"), where),
        overrides=_overrides(data.get("overrides", {}), where), description=data.get("description", ""))
    _check_override_names(spec.overrides, where)
    if spec.n_runs() > MAX_RUNS:
        raise CampaignSpecError(f"{where}: {spec.n_runs()} runs is more than {MAX_RUNS}")
    return spec


def load_spec(path: str) -> CampaignSpec:
    p = Path(path)
    if p.is_dir():
        raise CampaignSpecError(f"campaign spec {path!r}: is a directory, not a .toml file")
    if not p.is_file():
        raise CampaignSpecError(f"campaign spec {path!r}: no such file")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise CampaignSpecError(f"{path}: not valid TOML (not a UTF-8 text file)") from None
    except tomllib.TOMLDecodeError as e:
        raise CampaignSpecError(f"{path}: not valid TOML ({e})") from None
    except OSError as e:
        raise CampaignSpecError(f"campaign spec {path!r}: cannot read it ({e.strerror or e})") from None
    return build_spec(data, str(path), p.resolve().parent, p.stem)


def spec_from_flags(scenarios: str, filters: str, seeds: str, dtypes: str | None) -> CampaignSpec:
    """The shorthand ``--scenarios A,B --filters eskf,inekf --seeds 1-30 [--dtypes ...]``."""
    def split(s):
        return [x.strip() for x in s.split(",") if x.strip()]

    data = {"scenarios": split(scenarios), "filters": split(filters), "seeds": seeds}
    if dtypes:
        data["dtypes"] = split(dtypes)
    return build_spec(data, "campaign flags", None, "campaign")


def override_label(overrides: dict) -> str:
    """``name=value,...`` in the spec's order, or ``none``."""
    return ",".join(f"{k}={v}" for k, v in overrides.items()) if overrides else "none"


def run_key(code_version: str, sc: ScenarioRef, seed: int, filt: str, overrides: dict, dtype: str,
            duration_s: float | None) -> str:
    """The run's resume key: a hash of everything its result depends on."""
    doc = {"code": code_version, "scenario_sha256": sc.file_sha256, "scenario": sc.name, "seed": int(seed),
           "filter": filt, "overrides": overrides, "dtype": dtype, "duration_s": duration_s}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:20]


def expand(spec: CampaignSpec, code_version: str) -> list[Task]:
    """The campaign's tasks: scenario → override grid point → seed; each with its (filter, dtype, key) runs."""
    tasks = []
    for sc in spec.scenarios:
        for ov in spec.grid():
            for seed in spec.seeds:
                runs = tuple((f, dt, run_key(code_version, sc, seed, f, ov, dt, spec.duration_s))
                             for f in spec.filters for dt in spec.dtypes)
                tasks.append(Task(len(tasks), sc, seed, ov, runs, spec.duration_s))
    return tasks


_SOURCE_DIRS = ("estimator", "firmware_sim", "hil", "links")
_SOURCE_TOOLS = ("tools/report.py", "tools/nees.py", "tools/verdict.py", "tools/campaign_task.py")


def code_version() -> str:
    """A digest of the sources a run's result depends on (the packages, their data files, the metrics)."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    files = sorted(p for d in _SOURCE_DIRS for p in (root / d).rglob("*")
                   if p.is_file() and p.suffix in (".py", ".toml", ".json", ".xml") and "__pycache__" not in p.parts)
    files += [root / t for t in _SOURCE_TOOLS]
    for p in files:
        h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()[:16]
