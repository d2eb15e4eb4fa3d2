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


PACKAGES = ("estimator", "links", "firmware_sim", "hil", "tools")


def _import_cycles(graph, modules) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative): each is a cycle."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    found = []
    for root in sorted(modules):
        if root in index:
            continue
        work = [(root, iter(sorted(graph.find_modules_directly_imported_by(root) & modules)))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.find_modules_directly_imported_by(child) & modules))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                scc = []
                while True:
                    m = stack.pop()
                    on_stack.discard(m)
                    scc.append(m)
                    if m == node:
                        break
                if len(scc) > 1:
                    found.append(sorted(scc))
    return found


def test_no_package_has_an_import_cycle():
    """No module of a package imports itself back through others, counting function-level imports.

    A cycle hidden in a lazy import still ties two modules into one: the shared piece belongs in a
    module both can import (as hil/streams.py holds the seed streams the sensors and faults use).
    grimp reads every ``import`` statement, at module level or inside a function.
    """
    import grimp

    loops = []
    for pkg in PACKAGES:
        graph = grimp.build_graph(pkg)
        for scc in _import_cycles(graph, set(graph.modules)):
            # in a strongly connected component each module reaches each other: show the loop through two
            a, b = scc[:2]
            loops.append(f"{scc}: " + " -> ".join(graph.find_shortest_chain(importer=a, imported=b))
                         + " and back " + " -> ".join(graph.find_shortest_chain(importer=b, imported=a)))
    assert not loops, "import cycles:\n" + "\n".join(loops)


def test_the_cycle_finder_finds_a_cycle():
    """The finder itself on a hand-made graph: a → b → c → a is one cycle, d → a is none."""
    import grimp

    g = grimp.ImportGraph()
    for m in ("p", "p.a", "p.b", "p.c", "p.d"):
        g.add_module(m)
    for importer, imported in (("p.a", "p.b"), ("p.b", "p.c"), ("p.c", "p.a"), ("p.d", "p.a")):
        g.add_import(importer=importer, imported=imported)
    assert _import_cycles(g, set(g.modules)) == [["p.a", "p.b", "p.c"]]
