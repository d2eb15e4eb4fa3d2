"""The layer contracts of DESIGN §1, enforced with import-linter (see [tool.importlinter])."""

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_import_contracts_hold():
    exe = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    r = subprocess.run([exe], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "broken" not in r.stdout.lower() or "0 broken" in r.stdout.lower()


def test_contracts_cover_the_forbidden_edges():
    import tomllib

    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    by_src: dict[tuple, set] = {}
    for c in cfg["contracts"]:
        if c["type"] == "forbidden":
            by_src.setdefault(tuple(c["source_modules"]), set()).update(c["forbidden_modules"])
    assert {"links", "firmware_sim", "hil", "tools"} <= by_src[("estimator",)]
    assert {"hil", "tools"} <= by_src[("firmware_sim",)]
    assert {"estimator", "firmware_sim"} <= by_src[("links",)]
    assert {"tools", "estimator"} <= by_src[("hil",)]
    # issue 13: the layers, top to bottom, with links and estimator independent of each other
    layers = [c["layers"] for c in cfg["contracts"] if c["type"] == "layers"]
    assert ["tools", "hil", "firmware_sim", "links | estimator"] in layers


def test_every_package_opens_with_a_docstring():
    import importlib

    for pkg in ("estimator", "links", "firmware_sim", "hil", "tools"):
        doc = importlib.import_module(pkg).__doc__
        assert doc and len(doc.strip()) > 40, pkg


def test_ruff_is_clean():
    exe = shutil.which("ruff") or str(Path(sys.executable).with_name("ruff"))
    r = subprocess.run([exe, "check", "."], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
