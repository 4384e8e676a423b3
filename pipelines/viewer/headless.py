"""Driving `pointweave view` in a headless Chromium: a free port and the few DevTools Protocol calls the viewer's
browser test and ``scripts/viewer_screenshot.py`` need (over websockets, viser's own dependency)."""

from __future__ import annotations

import base64
import json
import socket
import time
import urllib.request

import numpy as np

__all__ = ["free_port", "wait_for", "DevTools"]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout: float, what: str, poll: float = 0.02):
    """``predicate()``'s first truthy value, polled every ``poll`` s; TimeoutError naming ``what`` after ``timeout``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll)
    raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")


class DevTools:
    """The first page of a Chromium started with ``--remote-debugging-port=port``."""

    def __init__(self, port: int, timeout: float = 30.0, reply_timeout: float = 60.0):
        from websockets.sync.client import connect

        deadline = time.monotonic() + timeout
        while True:
            try:
                pages = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json", timeout=2).read())
                page = next(p for p in pages if p.get("type") == "page")
                break
            except (OSError, StopIteration, ValueError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        self.ws = connect(page["webSocketDebuggerUrl"], max_size=64 * 2**20, open_timeout=10)
        self.next_id = 0
        self.reply_timeout = reply_timeout

    def call(self, method: str, **params):
        """One protocol call; its result (RuntimeError with the protocol's error)."""
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=self.reply_timeout))
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(msg["error"])
                return msg["result"]

    def js(self, expression: str):
        """The value of a JavaScript expression in the page."""
        return self.call("Runtime.evaluate", expression=expression, returnByValue=True)["result"].get("value")

    def click(self, text: str) -> bool:
        """Click the first button whose text starts with ``text``; False when there is none."""
        return self.js("(() => { const b = [...document.querySelectorAll('button')].find("
                       f"b => b.innerText.trim().startsWith({json.dumps(text)})); if (!b) return false; "
                       "b.click(); return true; })()")

    def screenshot(self) -> np.ndarray:
        """The page as a BGR image ``(H, W, 3)`` uint8."""
        import cv2

        data = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)

    def close(self) -> None:
        self.ws.close()
