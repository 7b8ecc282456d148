"""A small headless Chromium driver over the Chrome DevTools Protocol, for tests.

It loads a page the way a person's browser would and reports what went wrong
there (console errors, uncaught exceptions, failed or non-local loads), and
takes screenshots, so a test checks what is drawn, not only the HTML.

    with Chromium() as browser:
        load = browser.load(page.as_uri())
        boxes = browser.evaluate("...getBoundingClientRect()...")
        png = browser.screenshot()

Chromium is started with its own temporary profile and `--remote-debugging-port=0`;
the port it picked is read from the profile's DevToolsActivePort file, and the
driver talks to one page over the browser's websocket (a flat session). Every
step has a timeout, and leaving the `with` block always ends the browser's
process group and removes the profile, whatever happened.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import websocket

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
INSTALL_HINT = "install it: `apt-get install chromium` (Debian/Ubuntu; `make test` does)"


class BrowserError(RuntimeError):
    """Chromium did not start, did not answer in time, or a page command failed."""


class ChromiumNotFoundError(BrowserError):
    """No Chromium binary on this machine."""


def find_chromium() -> str:
    """The Chromium binary: $CHROMIUM, else the first of CANDIDATES on PATH, else
    ChromiumNotFoundError saying how to install it."""
    wanted = os.environ.get("CHROMIUM")
    if wanted:
        if shutil.which(wanted):
            return str(shutil.which(wanted))
        raise ChromiumNotFoundError(f"$CHROMIUM={wanted} is not an executable; {INSTALL_HINT}")
    for name in CANDIDATES:
        found = shutil.which(name)
        if found:
            return found
    raise ChromiumNotFoundError(f"no Chromium found (looked for {', '.join(CANDIDATES)} on "
                                f"PATH); {INSTALL_HINT}")


@dataclass
class PageLoad:
    """What happened while a page loaded: empty lists when all was well."""

    url: str
    console_errors: list[str] = field(default_factory=list)
    """console.error() calls and the browser's own error log entries."""
    exceptions: list[str] = field(default_factory=list)
    """Uncaught JavaScript exceptions."""
    failed_requests: list[str] = field(default_factory=list)
    """Loads that failed or answered with an HTTP error status."""
    requested_urls: list[str] = field(default_factory=list)
    """Every URL the page asked for (data: URLs included), in order."""


class Chromium:
    """One headless Chromium with one page; use as a context manager."""

    def __init__(self, binary: str | None = None, timeout_s: float = 20.0,
                 window: tuple[int, int] = (1400, 1000)) -> None:
        self.binary = binary
        self.timeout_s = timeout_s
        self.window = window
        self._proc: subprocess.Popen[bytes] | None = None
        self._home: Path | None = None
        self._ws: websocket.WebSocket | None = None
        self._session: str | None = None
        self._next_id = 0
        self._events: list[dict[str, Any]] = []

    @property
    def pid(self) -> int | None:
        """Chromium's process id (and its process group's), while it runs."""
        return self._proc.pid if self._proc is not None else None

    @property
    def home(self) -> Path | None:
        """The temporary folder of its profile and log, while it runs."""
        return self._home

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> Chromium:
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def start(self) -> None:
        binary = self.binary or find_chromium()
        self._home = Path(tempfile.mkdtemp(prefix="minions-chromium-"))
        profile = self._home / "profile"
        profile.mkdir()
        args = [binary, "--headless=new", "--no-sandbox", "--remote-debugging-port=0",
                f"--user-data-dir={profile}", "--no-first-run", "--no-default-browser-check",
                "--disable-gpu", "--disable-extensions", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--disable-default-apps",
                "--hide-scrollbars", "--mute-audio", "--force-device-scale-factor=1",
                f"--window-size={self.window[0]},{self.window[1]}", "about:blank"]
        with open(self._home / "chromium.log", "wb") as log:
            self._proc = subprocess.Popen(args, stdin=subprocess.DEVNULL,
                                          stdout=subprocess.DEVNULL, stderr=log,
                                          start_new_session=True)  # its own process group
        port, path = self._devtools_endpoint(profile / "DevToolsActivePort")
        self._ws = websocket.create_connection(f"ws://127.0.0.1:{port}{path}",
                                               timeout=self.timeout_s, suppress_origin=True)
        target = self.call("Target.createTarget", {"url": "about:blank"}, session=False)
        attached = self.call("Target.attachToTarget",
                             {"targetId": target["targetId"], "flatten": True}, session=False)
        self._session = str(attached["sessionId"])
        for domain in ("Page", "Runtime", "Log", "Network"):
            self.call(f"{domain}.enable")

    def _devtools_endpoint(self, port_file: Path) -> tuple[int, str]:
        """Wait for Chromium to write the port it listens on (and its browser path)."""
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            assert self._proc is not None
            if self._proc.poll() is not None:
                raise BrowserError(f"Chromium exited with code {self._proc.returncode} before "
                                   f"it listened:\n{self.log_tail()}")
            with contextlib.suppress(OSError):
                lines = port_file.read_text().split()
                if len(lines) >= 2 and lines[0].isdigit():
                    return int(lines[0]), lines[1]
            time.sleep(0.05)
        raise BrowserError(f"Chromium wrote no {port_file.name} in {self.timeout_s:.0f} s:\n"
                           f"{self.log_tail()}")

    def log_tail(self, chars: int = 2000) -> str:
        """The end of Chromium's stderr (for error messages)."""
        if self._home is None:
            return ""
        with contextlib.suppress(OSError):
            return (self._home / "chromium.log").read_text(errors="replace")[-chars:]
        return ""

    def close(self) -> None:
        """Close the browser, end its process group, remove its profile. Never raises."""
        if self._ws is not None:
            with contextlib.suppress(Exception):
                self.call("Browser.close", session=False, timeout_s=2.0)
            with contextlib.suppress(Exception):
                self._ws.close()
            self._ws = None
        if self._proc is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._proc.wait(timeout=3.0)
            # whatever is left of it (renderer, GPU and zygote processes share its group)
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self._proc.pid, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._proc.wait(timeout=5.0)
            self._proc = None
        if self._home is not None:
            shutil.rmtree(self._home, ignore_errors=True)
            self._home = None

    # ------------------------------------------------------------------ protocol
    def call(self, method: str, params: dict[str, Any] | None = None, session: bool = True,
             timeout_s: float | None = None) -> dict[str, Any]:
        """Send one command (to the page's session unless `session` is False) and return
        its result; events that arrive meanwhile are kept for `load` to read."""
        if self._ws is None:
            raise BrowserError("the browser is not started")
        self._next_id += 1
        message: dict[str, Any] = {"id": self._next_id, "method": method,
                                   "params": params or {}}
        if session and self._session is not None:
            message["sessionId"] = self._session
        self._ws.send(json.dumps(message))
        deadline = time.monotonic() + (timeout_s or self.timeout_s)
        while True:
            reply = self._receive(deadline, f"the answer to {method}")
            if reply.get("id") == message["id"]:
                if "error" in reply:
                    raise BrowserError(f"{method} failed: {reply['error']}")
                result = reply.get("result", {})
                return result if isinstance(result, dict) else {}
            if "method" in reply:
                self._events.append(reply)

    def _receive(self, deadline: float, waiting_for: str) -> dict[str, Any]:
        assert self._ws is not None
        left = deadline - time.monotonic()
        if left <= 0:
            raise BrowserError(f"timed out waiting for {waiting_for}")
        self._ws.settimeout(left)
        try:
            raw = self._ws.recv()
        except websocket.WebSocketTimeoutException:
            raise BrowserError(f"timed out waiting for {waiting_for}") from None
        except (websocket.WebSocketException, OSError) as exc:
            raise BrowserError(f"lost the browser waiting for {waiting_for}: {exc}\n"
                               f"{self.log_tail()}") from exc
        message = json.loads(raw)
        return message if isinstance(message, dict) else {}

    def wait_event(self, method: str, timeout_s: float | None = None) -> dict[str, Any]:
        """The first event `method` of the page (kept ones first)."""
        for i, event in enumerate(self._events):
            if event.get("method") == method:
                return self._events.pop(i)
        deadline = time.monotonic() + (timeout_s or self.timeout_s)
        while True:
            message = self._receive(deadline, method)
            if message.get("method") == method:
                return message
            if "method" in message:
                self._events.append(message)

    def _drain(self, seconds: float) -> None:
        """Keep the events that arrive within `seconds` (late console messages)."""
        deadline = time.monotonic() + seconds
        with contextlib.suppress(BrowserError):
            while True:
                message = self._receive(deadline, "late events")
                if "method" in message:
                    self._events.append(message)

    # ------------------------------------------------------------------ page
    def load(self, url: str, settle_s: float = 0.3) -> PageLoad:
        """Navigate to `url`, wait for its load event (images decoded), and report what
        went wrong on the way."""
        self._events.clear()
        navigated = self.call("Page.navigate", {"url": url})
        if navigated.get("errorText"):
            raise BrowserError(f"cannot load {url}: {navigated['errorText']}")
        self.wait_event("Page.loadEventFired")
        self._drain(settle_s)
        return self._page_load(url)

    def _page_load(self, url: str) -> PageLoad:
        load = PageLoad(url)
        urls: dict[str, str] = {}
        for event in self._events:
            method, params = event.get("method"), event.get("params", {})
            if method == "Network.requestWillBeSent":
                urls[params["requestId"]] = params["request"]["url"]
                load.requested_urls.append(params["request"]["url"])
            elif method == "Network.loadingFailed":
                load.failed_requests.append(f"{urls.get(params['requestId'], '?')}: "
                                            f"{params.get('errorText', '?')}")
            elif method == "Network.responseReceived" and \
                    int(params["response"].get("status") or 0) >= 400:
                load.failed_requests.append(f"{params['response']['url']}: HTTP "
                                            f"{params['response']['status']}")
            elif method == "Runtime.consoleAPICalled" and params.get("type") in ("error",
                                                                                 "assert"):
                load.console_errors.append(" ".join(
                    str(a.get("value", a.get("description", ""))) for a in params["args"]))
            elif method == "Runtime.exceptionThrown":
                details = params.get("exceptionDetails", {})
                load.exceptions.append(str(details.get("exception", {}).get(
                    "description", details.get("text", "?"))))
            elif method == "Log.entryAdded" and params["entry"].get("level") == "error":
                entry = params["entry"]
                load.console_errors.append(f"{entry.get('text', '')} {entry.get('url', '')}")
        return load

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (JSON-able values)."""
        result = self.call("Runtime.evaluate", {"expression": expression,
                                                "returnByValue": True, "awaitPromise": True})
        if "exceptionDetails" in result:
            raise BrowserError(f"{expression!r} threw: {result['exceptionDetails']}")
        return result.get("result", {}).get("value")

    def screenshot(self) -> bytes:
        """A PNG of the whole page, at one screenshot pixel per CSS pixel."""
        size = self.call("Page.getLayoutMetrics")["cssContentSize"]
        clip = {"x": 0, "y": 0, "width": size["width"], "height": size["height"], "scale": 1}
        shot = self.call("Page.captureScreenshot", {"format": "png", "clip": clip,
                                                    "captureBeyondViewport": True})
        return base64.b64decode(shot["data"])
