"""tracker/ is the core: it imports nothing from calibration/ or server/ (nor FastAPI)."""

import pkgutil
import subprocess
import sys
from pathlib import Path

import tracker

REPO = Path(__file__).resolve().parents[1]


def test_tracker_imports_nothing_from_calibration_or_server():
    modules = [m.name for m in pkgutil.walk_packages(tracker.__path__, "tracker.")]
    assert "tracker.fuse.fusion" in modules and "tracker.sim.dataset" in modules
    code = (
        "import sys, importlib\n"
        "for blocked in ('calibration', 'server', 'fastapi', 'uvicorn'):\n"
        "    sys.modules[blocked] = None  # any import of them now raises ImportError\n"
        f"for m in {modules!r}:\n"
        "    importlib.import_module(m)\n"
        "print('ok')\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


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
