"""tracker/ is the core: it imports nothing from calibration/ or server/ (nor FastAPI); every
module of tracker/ and server/ imports on its own, and the import graph has no circle."""

import ast
import functools
import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import server
import tracker

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("tracker", "server", "calibration")
BLOCKED = ("calibration", "server", "fastapi", "uvicorn")  # what tracker/ must not import

# One interpreter, each module imported in turn with none of ours in sys.modules (third-party
# modules stay: a C extension cannot be imported twice), so a module that works only after
# another of ours has been imported first fails here. tracker/'s modules come first, with
# BLOCKED made unimportable; then server/'s, with them importable again.
_ISOLATED = """
import importlib, json, sys
ours = {ours!r}
failed = {{}}
for phase, mods in (("tracker", {tracker_modules!r}), ("server", {server_modules!r})):
    for m in mods:
        for k in [k for k in sys.modules if k.split(".")[0] in ours]:
            del sys.modules[k]
        for b in {blocked!r}:
            if phase == "tracker":
                sys.modules[b] = None  # any import of it now raises ImportError
            elif sys.modules.get(b, 0) is None:
                del sys.modules[b]
        try:
            importlib.import_module(m)
        except BaseException as exc:  # noqa: BLE001 - reported by module
            failed[m] = f"{{type(exc).__name__}}: {{exc}}"
print(json.dumps(failed))
"""


def _walk(pkg) -> list[str]:
    return [pkg.__name__] + [m.name for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + ".")]


@pytest.fixture(scope="module")
def isolated_import_failures() -> dict[str, str]:
    """module -> the error importing it alone (~5 s of CPU for the ~90 modules)."""
    tracker_modules, server_modules = _walk(tracker), _walk(server)
    assert "tracker.fuse.fusion" in tracker_modules and "tracker.sim.dataset" in tracker_modules
    assert "server.app" in server_modules and "server.process" in server_modules
    code = _ISOLATED.format(ours=PACKAGES, tracker_modules=tracker_modules, server_modules=server_modules,
                            blocked=BLOCKED)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=240)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_tracker_imports_nothing_from_calibration_or_server(isolated_import_failures):
    bad = {m: e for m, e in isolated_import_failures.items() if m.split(".")[0] == "tracker"}
    assert not bad, bad


def test_every_server_module_imports_alone(isolated_import_failures):
    bad = {m: e for m, e in isolated_import_failures.items() if m.split(".")[0] == "server"}
    assert not bad, bad


def test_no_source_line_in_tracker_names_them():
    for p in (REPO / "tracker").rglob("*.py"):
        for line in p.read_text().splitlines():
            s = line.strip()
            if s.startswith(("import ", "from ")):
                assert not s.split()[1].split(".")[0] in ("calibration", "server"), f"{p}: {s}"


def _tracker_imports(path: Path) -> set[str]:
    """The tracker.* modules a file imports anywhere in it (functions included)."""
    import ast

    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return {m for m in out if m.startswith("tracker.")}


def test_stages_meet_only_at_their_types():
    """Detection, fusion and the arm fit are stages that know each other only by the data and
    settings types between them (tracker/datatypes.py, <stage>/settings.py); the Tracker
    (tracker/fuse/pipeline.py) composes them; the config schema holds only settings types."""
    rules = {  # folder -> the other stages' modules it must not import (prefixes), but for exceptions
        "detect": (("tracker.fuse", "tracker.arm"), ()),
        "fuse": (("tracker.detect", "tracker.arm"), ("pipeline.py",)),
        "arm": (("tracker.detect", "tracker.fuse"), ()),
    }
    for folder, (blocked, exempt) in rules.items():
        for p in sorted((REPO / "tracker" / folder).glob("*.py")):
            if p.name in exempt:
                continue
            bad = {m for m in _tracker_imports(p) if m.startswith(blocked) and not m.endswith(".settings")}
            assert not bad, f"{p.relative_to(REPO)} imports {sorted(bad)}"
    config = _tracker_imports(REPO / "tracker" / "io" / "config.py")
    assert config <= {"tracker.errors", "tracker.io.scene", "tracker.detect.settings", "tracker.fuse.settings",
                      "tracker.sim.settings"}, config
    for p in (REPO / "tracker").rglob("settings.py"):  # validated schemas: no stage maths behind them
        assert _tracker_imports(p) <= {"tracker.io.scene"}, p


def _module_files() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in (REPO / pkg).rglob("*.py"):
            parts = list(p.relative_to(REPO).with_suffix("").parts)
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return out


@functools.cache
def import_graph() -> dict[str, set[str]]:
    """module -> the modules of ours it imports: every import statement in its source, at the
    top, in a function or under TYPE_CHECKING alike (a lazy import hides a circle, it does not
    cut it). `from a.b import c` is an edge to a.b.c when that is a module, else to a.b."""
    files = _module_files()

    def owner(name: str) -> str | None:
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for mod, path in files.items():
        here = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets |= {owner(a.name) for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(here[: len(here) - node.level + 1] + ([base] if base else []))
                targets |= {owner(f"{base}.{a.name}") if f"{base}.{a.name}" in files else owner(base)
                            for a in node.names}
        graph[mod] = targets - {None, mod}
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's, iterative)."""
    index, low, on, stack, out = {}, {}, set(), [], []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on.add(root)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return sorted(out)


def test_the_circle_finder_finds_a_circle():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": {"e"} - {"e"}}
    assert circles(g) == [["a", "b", "c"]]
    graph = import_graph()
    assert "tracker.datatypes" in graph["tracker.fuse.fusion"]  # an edge the graph must have
    assert "server" not in {m.split(".")[0] for m in graph["tracker.fuse.pipeline"]}


def test_the_import_graph_has_no_circle():
    found = circles(import_graph())
    assert not found, found
