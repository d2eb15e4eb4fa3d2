"""The plant in a worker process gives the same truth, bit for bit, as the plant inline."""

from __future__ import annotations

import copy
import json
from dataclasses import fields

import pytest

from hil.plant_worker import PlantWorker, open_plant, resolve_mode
from hil.scenario import load_scenario
from hil.truth import TruthBlock
from hil.vehicle import make_plant

pytestmark = pytest.mark.timeout(120)


@pytest.mark.parametrize("name", ["cruise", "hover_box"])
def test_worker_blocks_equal_inline_blocks(name):
    sc = load_scenario(name)
    sizes = [1000, 1000, 250]
    w = PlantWorker(sc, 1000, 7, sizes)
    w.start()
    p = make_plant(sc, 1000, 7)
    p.start()
    for n in sizes:
        a, b = w.step_block(n), p.step_block(n)
        for f in fields(TruthBlock):
            x, y = getattr(a, f.name), getattr(b, f.name)
            assert x.dtype == y.dtype and x.shape == y.shape
            assert x.tobytes() == y.tobytes(), f.name
    assert w.step_ns > 0 and w._proc is None          # closed itself after the last block


def test_worker_rejects_unplanned_block_and_forwards_errors():
    sc = load_scenario("cruise")
    w = PlantWorker(sc, 1000, 1, [1000])
    w.start()
    with pytest.raises(ValueError, match="1 blocks; block 0 of 500"):
        w.step_block(500)
    w.close()
    bad = copy.deepcopy(sc)
    bad["vehicle"] = "no_such_aircraft"
    w = PlantWorker(bad, 1000, 1, [1000])
    w.start()
    with pytest.raises(RuntimeError, match="plant worker"):
        w.step_block(1000)
    assert w._proc is None


def test_modes():
    assert resolve_mode("inline") == "inline"
    assert resolve_mode("process") == "process"
    assert resolve_mode("auto") in ("inline", "process")
    with pytest.raises(ValueError, match="plant mode"):
        resolve_mode("gpu")
    plant = open_plant(load_scenario("static"), 1000, 1, [10], "inline")
    assert len(plant.step_block(10)) == 10


def test_run_with_worker_equals_inline_run(tmp_path):
    from tools.cli import main

    outs = {}
    for mode in ("process", "inline"):
        d = tmp_path / mode
        assert main(["run", "--duration", "6", "--seed", "3", "--out", str(d), "--quiet", "--mavlink-out", "none",
                     "--zenoh", "none", "--plant", mode]) == 0
        outs[mode] = d
    assert (outs["process"] / "estimate.csv").read_bytes() == (outs["inline"] / "estimate.csv").read_bytes()
    rep = json.loads((outs["process"] / "report.json").read_text())
    assert rep["plant"]["mode"] == "process" and rep["plant"]["worker_step_s"] > 0
    assert json.loads((outs["inline"] / "report.json").read_text())["plant"]["mode"] == "inline"
