"""A headless Chromium driven over the Chrome DevTools Protocol (CDP), for the page tests.

Debian's `chromium` package; `Browser.find()` is None where it is not installed. The
protocol is spoken with the `websockets` package: one page target, commands by id."""

from __future__ import annotations

import base64
import contextlib
import itertools
import json
import re
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import httpx
from websockets.sync.client import connect


class CDPError(RuntimeError):
    pass


class Browser:
    """chromium --headless=new with its own profile; `page` is one tab's CDP session."""

    def __init__(self, exe: str, width: int = 1400, height: int = 1500):
        self.profile = tempfile.mkdtemp(prefix="armtrack-chromium-")
        # --no-sandbox: the tests run as root in a container, where Chromium's sandbox cannot start
        self.proc = subprocess.Popen(
            [exe, "--headless=new", "--remote-debugging-port=0", f"--user-data-dir={self.profile}", "--no-sandbox",
             "--disable-gpu", "--disable-dev-shm-usage", "--no-first-run", "--no-default-browser-check",
             "--disable-extensions", "--disable-background-networking", f"--window-size={width},{height}",
             "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.port = self._read_port(timeout_s=60)
        targets = httpx.get(f"http://127.0.0.1:{self.port}/json/list", timeout=10).json()
        page = next(t for t in targets if t["type"] == "page")
        self.page = Page(page["webSocketDebuggerUrl"])

    @staticmethod
    def find() -> str | None:
        return shutil.which("chromium") or shutil.which("chromium-browser")

    def _read_port(self, timeout_s: float) -> int:
        """The DevTools port, from 'DevTools listening on ws://127.0.0.1:PORT/...' on stderr."""
        found: list[int] = []
        lines: list[str] = []

        def read():
            for line in self.proc.stderr:
                lines.append(line)
                m = re.search(r"DevTools listening on ws://[^:]+:(\d+)/", line)
                if m and not found:
                    found.append(int(m.group(1)))
            # keep draining stderr so the browser never blocks on a full pipe

        threading.Thread(target=read, daemon=True).start()
        t0 = time.monotonic()
        while not found:
            if self.proc.poll() is not None or time.monotonic() - t0 > timeout_s:
                self.close()
                raise CDPError("chromium did not start its DevTools server: " + "".join(lines[-20:]))
            time.sleep(0.05)
        return found[0]

    def close(self) -> None:
        if getattr(self, "page", None) is not None:
            self.page.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        shutil.rmtree(self.profile, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class Page:
    """One tab: send(method, **params) -> result; events are kept in `events`."""

    def __init__(self, ws_url: str):
        self._stack = contextlib.ExitStack()
        self.ws = self._stack.enter_context(connect(ws_url, max_size=None, open_timeout=30, ping_interval=None))
        self.ids = itertools.count(1)
        self.events: list[dict] = []
        self.send("Page.enable")
        self.send("Runtime.enable")

    def send(self, method: str, timeout_s: float = 30.0, **params):
        i = next(self.ids)
        self.ws.send(json.dumps({"id": i, "method": method, "params": params}))
        t0 = time.monotonic()
        while True:
            left = timeout_s - (time.monotonic() - t0)
            if left <= 0:
                raise CDPError(f"{method}: no answer within {timeout_s} s")
            msg = json.loads(self.ws.recv(timeout=left))
            if msg.get("id") == i:
                if "error" in msg:
                    raise CDPError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            self.events.append(msg)

    def navigate(self, url: str) -> None:
        self.events.clear()  # console errors are those of this page load on
        self.send("Page.navigate", url=url)

    def eval(self, expression: str):
        """The JSON value of a JavaScript expression in the page (exceptions raised here)."""
        r = self.send("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise CDPError(f"{expression[:80]}...: {r['exceptionDetails'].get('exception', r['exceptionDetails'])}")
        return r["result"].get("value")

    def console_errors(self) -> list[str]:
        out = []
        for e in self.events:
            if e.get("method") == "Runtime.exceptionThrown":
                out.append(str(e["params"]["exceptionDetails"].get("exception", {}).get("description")))
            elif e.get("method") == "Runtime.consoleAPICalled" and e["params"]["type"] == "error":
                out.append(" ".join(str(a.get("value", a.get("description"))) for a in e["params"]["args"]))
        return out

    def screenshot(self, path: Path) -> Path:
        r = self.send("Page.captureScreenshot", format="png", captureBeyondViewport=True)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(base64.b64decode(r["data"]))
        return path

    def close(self) -> None:
        try:
            self._stack.close()
        except Exception:  # noqa: BLE001 - the browser may already be gone
            pass
