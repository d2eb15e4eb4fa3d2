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
    assert {"hil", "tools"} <= by_src[("replay",)]          # issue 14: a log, not the simulator, feeds it
    # issue 13: the layers, top to bottom, with links and estimator independent of each other (and the
    # simulator and the log replay side by side, issue 14)
    layers = [c["layers"] for c in cfg["contracts"] if c["type"] == "layers"]
    assert ["tools", "hil | replay", "firmware_sim", "links | estimator"] in layers


def test_every_package_opens_with_a_docstring():
    import importlib

    for pkg in ("estimator", "links", "firmware_sim", "hil", "replay", "tools"):
        doc = importlib.import_module(pkg).__doc__
        assert doc and len(doc.strip()) > 40, pkg


def test_ruff_is_clean():
    exe = shutil.which("ruff") or str(Path(sys.executable).with_name("ruff"))
    r = subprocess.run([exe, "check", "."], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr


PACKAGES = ("estimator", "links", "firmware_sim", "hil", "replay", "tools")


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


def test_kernel_cache_is_keyed_by_the_estimator_sources(tmp_path):
    """numba's cache only checks the kernel's own file: the cache folder must change with any source."""
    import estimator

    pkg = tmp_path / "estimator"
    shutil.copytree(ROOT / "estimator", pkg, ignore=shutil.ignore_patterns("__pycache__"))
    d0 = estimator.kernel_cache_dir(pkg)
    assert d0.parent == tmp_path / ".numba_cache" and d0 == estimator.kernel_cache_dir(pkg)
    update = pkg / "core" / "update.py"                 # a callee file, not the file of the ESKF's kernels
    update.write_text(update.read_text() + "\n# edit\n")
    d1 = estimator.kernel_cache_dir(pkg)
    assert d1 != d0
    update.write_text(update.read_text().removesuffix("\n# edit\n"))
    assert estimator.kernel_cache_dir(pkg) == d0          # switching back finds the old cache


def test_kernels_cache_into_the_keyed_folder_unless_numba_cache_dir_is_set(tmp_path):
    import os

    code = ("import estimator.eskf.kernels, numba.core.config as c, estimator as e; "
            "print(c.CACHE_DIR); print(e.kernel_cache_dir())")
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT,
                         check=True).stdout.split()
    assert out[0] == out[1] and "/.numba_cache/" in out[0]
    env["NUMBA_CACHE_DIR"] = str(tmp_path)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT,
                         check=True).stdout.split()
    assert out[0] == str(tmp_path)


# issue 13: no god functions in the plain-Python layers (compiled kernels are exempt)
GOD_FUNCTION_LINES = 120
PLAIN_PYTHON_PACKAGES = ("hil", "firmware_sim", "tools", "links")


def _long_functions(path: Path, limit: int) -> list[str]:
    import ast

    tree = ast.parse(path.read_text(), filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            n_lines = node.end_lineno - node.lineno + 1
            compiled = any("jit" in ast.unparse(d) for d in node.decorator_list)
            if n_lines > limit and not compiled:
                where = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
                out.append(f"{where}:{node.lineno} {node.name} ({n_lines} lines)")
    return out


def test_no_plain_python_function_is_over_120_lines():
    found = [f for pkg in PLAIN_PYTHON_PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))
             for f in _long_functions(p, GOD_FUNCTION_LINES)]
    assert not found, "split these functions:\n" + "\n".join(found)


def test_the_long_function_finder_finds_one(tmp_path):
    body = "\n".join(f"    x{i} = {i}" for i in range(GOD_FUNCTION_LINES))
    src = tmp_path / "god.py"
    src.write_text(f"def god():\n{body}\n\n\n@njit(cache=True)\ndef kernel():\n{body}\n")
    found = _long_functions(src, GOD_FUNCTION_LINES)
    assert len(found) == 1 and " god " in found[0]
