"""Campaign spec validation, the CLI's error lines, the Parquet columns and the Wilcoxon compare (no Dask).

The campaigns themselves run in tests/test_campaign_dask.py.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.conftest import kfsitl
from tools.campaign_spec import CampaignSpecError, load_spec, parse_seeds, spec_from_flags


def _error_line(r) -> str:
    assert r.returncode == 2, (r.stdout, r.stderr)
    # the CLI's argparse errors come after its one-line usage hint (tools/cli_common.Parser), as for `run`
    lines = [x for x in r.stderr.strip().splitlines() if not x.startswith("usage: kfsitl")]
    assert len(lines) == 1 and lines[0].startswith(("kfsitl: error: ", "kfsitl campaign: error: ")), r.stderr
    assert "Traceback" not in r.stderr
    return lines[0]


def test_parse_seeds_ranges_lists_and_errors():
    assert parse_seeds("1-3,7,9-10") == [1, 2, 3, 7, 9, 10]
    assert parse_seeds("5") == [5]
    assert parse_seeds([3, 1]) == [3, 1]
    for bad in ("1-", "a", "3-1", "1,,2", "1-3,2", "-1", [], [1, True], 7):
        with pytest.raises(CampaignSpecError):
            parse_seeds(bad)


def _spec_file(tmp_path, text: str):
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


def test_spec_file_is_validated_like_a_scenario(tmp_path):
    good = 'scenarios = ["cruise"]\nfilters = ["eskf", "mekf"]\nseeds = "1-3"\nduration_s = 12\n'
    s = load_spec(str(_spec_file(tmp_path, good)))
    assert [x.name for x in s.scenarios] == ["cruise"] and s.seeds == [1, 2, 3] and s.n_runs() == 6
    assert s.name == "c" and s.duration_s == 12.0 and s.dtypes == ["float64"]
    cases = {
        good + "colour = 1\n": "unknown key 'colour'",
        good.replace('"1-3"', '"1-x"'): "bad seed list",
        good.replace('["eskf", "mekf"]', '["eskf", "kalman"]'): "unknown filter 'kalman'",
        good.replace('["cruise"]', '["nowhere.toml"]'): "nowhere.toml",
        good.replace('["cruise"]', '["cruise", "cruise"]'): "twice",
        good.replace("12", "-1"): "duration_s",
        good + 'dtypes = ["float16"]\n': "unknown dtype 'float16'",
        'filters = ["eskf"]\nseeds = "1"\n': "missing key 'scenarios'",
        good + "seeds = 3\n": "not valid TOML",
        good + "[overrides]\ngyro_noise_scal = [1.0, 3.0]\n": "unknown override 'gyro_noise_scal'",
    }
    for text, msg in cases.items():
        with pytest.raises(CampaignSpecError, match=msg):
            load_spec(str(_spec_file(tmp_path, text)))
    ok = load_spec(str(_spec_file(tmp_path, good + "[overrides]\ngnss_delay_ms = [60.0, 120.0]\n")))
    assert ok.overrides == {"gnss_delay_ms": [60.0, 120.0]} and ok.n_runs() == 12


def test_custom_scenario_file_beside_the_spec_and_its_hash(tmp_path):
    from hil.scenario import SCENARIO_DIR

    custom = (SCENARIO_DIR / "cruise.toml").read_text().replace('name = "cruise"', 'name = "my_cruise"')
    (tmp_path / "mine.toml").write_text(custom)
    s = load_spec(str(_spec_file(tmp_path, 'scenarios = ["mine.toml", "cruise"]\nfilters = ["eskf"]\nseeds = [1]\n')))
    a, b = s.scenarios
    assert a.name == "my_cruise" and b.name == "cruise" and a.file_sha256 != b.file_sha256
    from tools.campaign_spec import expand

    keys = [r[2] for t in expand(s, "v1") for r in t.runs]
    assert len(set(keys)) == 2                                  # the scenario file's hash is in the key
    keys2 = [r[2] for t in expand(s, "v2") for r in t.runs]
    assert not set(keys) & set(keys2)                           # so is the code version


def test_run_key_covers_seed_filter_overrides_dtype():
    from tools.campaign_spec import run_key

    s = spec_from_flags("cruise", "eskf", "1", None)
    sc = s.scenarios[0]
    base = run_key("v", sc, 1, "eskf", {}, "float64", None)
    assert base == run_key("v", sc, 1, "eskf", {}, "float64", None)
    others = [run_key("v", sc, 2, "eskf", {}, "float64", None), run_key("v", sc, 1, "mekf", {}, "float64", None),
              run_key("v", sc, 1, "eskf", {"gyro_noise_scale": 3.0}, "float64", None),
              run_key("v", sc, 1, "eskf", {}, "float32", None), run_key("v", sc, 1, "eskf", {}, "float64", 20.0)]
    assert len({base, *others}) == 6


def test_cli_bad_input_is_one_error_line(tmp_path):
    spec = _spec_file(tmp_path, 'scenarios = ["cruise"]\nfilters = ["eskf"]\nseeds = "1"\nbogus = 2\n')
    out = str(tmp_path / "o")
    assert "unknown key 'bogus'" in _error_line(kfsitl("campaign", str(spec), "--out", out))
    assert "bad seed list" in _error_line(kfsitl("campaign", "--scenarios", "cruise", "--seeds", "1..4", "--out", out))
    assert "unknown scenario 'atlantis'" in _error_line(
        kfsitl("campaign", "--scenarios", "cruise,atlantis", "--seeds", "1", "--out", out))
    assert "no such file" in _error_line(kfsitl("campaign", str(tmp_path / "none.toml"), "--out", out))
    assert "shorthand" in _error_line(kfsitl("campaign", str(spec), "--seeds", "1", "--out", out))
    assert "--scheduler" in _error_line(kfsitl("campaign", "--scenarios", "cruise", "--seeds", "1",
                                               "--scheduler", "localhost", "--out", out))
    assert "runs.parquet" in _error_line(kfsitl("campaign", "compare", str(tmp_path), str(tmp_path)))
    assert not (tmp_path / "o" / "runs.parquet").exists()


def test_parquet_columns_take_one_type_each(tmp_path):
    from tools.campaign_store import read_parquet, write_parquet

    rows = [{"scenario": "a", "filter": "eskf", "seed": 1, "x.int": 3, "x.mixed": 2, "x.flag": True, "x.s": "k"},
            {"scenario": "a", "filter": "mekf", "seed": 2, "x.int": None, "x.mixed": 2.5, "x.only_here": 1.0,
             "error": "ValueError: no"}]
    write_parquet(rows, tmp_path / "r.parquet")
    import pyarrow.parquet as pq

    t = pq.read_table(tmp_path / "r.parquet")
    assert str(t.schema.field("x.int").type) == "int64" and str(t.schema.field("x.mixed").type) == "double"
    assert str(t.schema.field("x.flag").type) == "bool"
    back = read_parquet(tmp_path / "r.parquet")
    assert back[0]["x.only_here"] is None and back[1]["x.mixed"] == 2.5 and back[1]["error"] == "ValueError: no"


def test_wilcoxon_compare_flags_a_shift_not_noise():
    from tools.campaign_compare import compare_metric

    rng = np.random.default_rng(0)
    a = list(rng.normal(1.0, 0.1, 12))
    assert compare_metric(a, a, 0.01)["verdict"] == "identical"
    shifted = compare_metric(a, [x * 1.5 for x in a], 0.01)
    assert shifted["moved"] and shifted["verdict"] == "worse" and shifted["p"] < 0.01
    noise = compare_metric(a, list(np.array(a) + rng.normal(0, 0.1, 12)), 0.01)
    assert not noise["moved"]
    assert compare_metric(a[:7], [x + 1 for x in a[:7]], 0.01)["verdict"] == "too few pairs"   # p ≥ 2/2^7
    assert compare_metric(a[:8], [x + 1 for x in a[:8]], 0.01)["moved"]


def test_compare_of_two_written_campaigns(tmp_path):
    """compare reads runs.parquet, pairs by seed, and flags the degraded side only."""
    from tools.campaign_compare import compare
    from tools.campaign_store import write_parquet

    rng = np.random.default_rng(3)

    def rows(scale, ov="none"):
        return [{"scenario": "cruise", "filter": "eskf", "dtype": "float64", "overrides": ov, "seed": s, "ok": True,
                 "attitude_rmse_deg.roll": 0.2 * scale + 0.01 * rng.standard_normal(), "attitude_rmse_deg.pitch": 0.2,
                 "attitude_rmse_deg.yaw": 0.3, "position_rmse_m.horizontal": 1.0, "position_rmse_m.down": 1.0,
                 "velocity_rmse_mps.north": 0.1, "velocity_rmse_mps.east": 0.1, "velocity_rmse_mps.down": 0.1}
                for s in range(1, 11)]
    for name, r in (("a", rows(1.0)), ("b", rows(3.0, "gyro_noise_scale=3"))):
        (tmp_path / name).mkdir()
        write_parquet(r, tmp_path / name / "runs.parquet")
    doc = compare(str(tmp_path / "a"), str(tmp_path / "b"))
    assert [m["metric"] for m in doc["moved"]] == ["rmse.roll"]
    assert doc["groups"][0]["overrides"] == "none → gyro_noise_scale=3"
    same = compare(str(tmp_path / "a"), str(tmp_path / "a"))
    assert same["moved"] == [] and json.dumps(same)
