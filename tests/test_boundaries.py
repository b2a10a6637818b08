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
