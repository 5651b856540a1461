"""Headless Chromium driven over the DevTools protocol (CDP) with the `websockets` package,
for browser tests and pictures without Playwright (not in requirements.lock): navigate, evaluate
JavaScript, click, type, take screenshots.

    with Browser(width=900, height=640) as page:
        page.navigate("http://127.0.0.1:8000/")
        page.wait_for("document.title === 'InsActor live'")
        png = page.screenshot()                      # (H, W, 3) uint8
"""

from __future__ import annotations

import base64
import io
import itertools
import json
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image
from websockets.sync.client import connect

from core.viz.render_character import CHROMIUM_FLAGS, end_process_group, find_chromium

LAUNCH_TIMEOUT_S = 60.0


class Browser:
    """One headless Chromium with one page, closed (with all its processes) on exit."""

    def __init__(self, width: int = 900, height: int = 640) -> None:
        self.width, self.height = width, height
        self._ids = itertools.count(1)

    def __enter__(self) -> Browser:
        self._profile = tempfile.TemporaryDirectory(prefix="chromium-profile-",
                                                    ignore_cleanup_errors=True)
        self._log = tempfile.TemporaryFile()
        command = [find_chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={self._profile.name}",
                   f"--window-size={self.width},{self.height}", "--remote-debugging-port=0",
                   "about:blank"]
        self._process = subprocess.Popen(command, stdout=self._log, stderr=self._log,
                                         start_new_session=True)
        try:
            self._socket = connect(self._page_url(), max_size=None, open_timeout=30)
            self.call("Page.enable")
            self.call("Runtime.enable")
        except BaseException:
            self._close_process()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._socket.close()
        self._close_process()

    def _close_process(self) -> None:
        end_process_group(self._process)
        self._log.close()
        self._profile.cleanup()

    def log_tail(self, chars: int = 3000) -> str:
        """The end of Chromium's own output (for failure messages)."""
        self._log.seek(0)
        return self._log.read().decode(errors="replace")[-chars:]

    def _page_url(self) -> str:
        """The page target's DevTools websocket, once Chromium has written its port."""
        port_file = Path(self._profile.name) / "DevToolsActivePort"
        deadline = time.monotonic() + LAUNCH_TIMEOUT_S
        while time.monotonic() < deadline:
            if self._process.poll() is not None:
                raise RuntimeError(f"chromium exited: {self.log_tail()}")
            if port_file.exists() and port_file.read_text().strip():
                port = int(port_file.read_text().split()[0])
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list") as reply:
                    targets = json.load(reply)
                pages = [t for t in targets if t["type"] == "page"]
                if pages:
                    return pages[0]["webSocketDebuggerUrl"]
            time.sleep(0.1)
        raise TimeoutError("chromium did not open its DevTools port in time")

    def call(self, method: str, timeout: float = 60.0, **params: Any) -> dict[str, Any]:
        """One CDP command; returns its result (events in between are skipped)."""
        message_id = next(self._ids)
        self._socket.send(json.dumps({"id": message_id, "method": method, "params": params}))
        deadline = time.monotonic() + timeout
        while True:
            reply = json.loads(self._socket.recv(timeout=max(0.01, deadline - time.monotonic())))
            if reply.get("id") == message_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply["result"]

    def navigate(self, url: str) -> None:
        self.call("Page.navigate", url=url)

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (awaited if it is a promise)."""
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True,
                           awaitPromise=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression}: {result['exceptionDetails']}")
        return result["result"].get("value")

    def wait_for(self, expression: str, timeout: float = 60.0) -> Any:
        """Poll a JavaScript expression until it is truthy; returns its value."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                value = self.evaluate(expression)
            except RuntimeError:  # e.g. the page is still loading
                value = None
            if value:
                return value
            time.sleep(0.2)
        raise TimeoutError(f"timed out waiting for {expression}")

    def click(self, x: float, y: float) -> None:
        """A left click at page coordinates (x, y) [CSS px]."""
        for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left",
                      buttons=0 if kind == "mouseReleased" else 1, clickCount=1)

    def type_text(self, text: str) -> None:
        """Type into the focused element."""
        self.call("Input.insertText", text=text)

    def press_enter(self) -> None:
        for kind in ("keyDown", "keyUp"):
            self.call("Input.dispatchKeyEvent", type=kind, key="Enter", code="Enter",
                      windowsVirtualKeyCode=13, text="\r" if kind == "keyDown" else "")

    def screenshot(self) -> np.ndarray:
        """The visible page as (H, W, 3) uint8."""
        data = self.call("Page.captureScreenshot", format="png")["data"]
        return np.asarray(Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB"))
