"""Headless Chromium over the DevTools protocol: screenshots of the browser viewer and its tests.

Standard library only: Chromium is started with ``--remote-debugging-pipe`` and reads DevTools-protocol (CDP)
messages, JSON each ended by a NUL byte, on its file descriptor 3 and writes replies and events on 4.  WebGL
without a GPU runs on ANGLE's SwiftShader (``--use-angle=swiftshader --enable-unsafe-swiftshader``), a CPU
Vulkan implementation: the same frames on every machine, GPU or not.

The browser is found as ``$BTFBENCH_CHROMIUM``, else ``chromium``, ``chromium-browser``, ``google-chrome`` on the
``PATH`` (:func:`find_chromium`); :class:`BrowserUnavailableError` (an ``OSError``: exit code 3 on the command
line) says how to install it when there is none.

:func:`capture_frame` opens a viewer page (:func:`btfbench.gpu.webgl.build_page`) with ``#headless=1`` and asks
it for one frame (``window.btfViewer.frame(state)``), returning the PNG bytes of the canvas: panel ``i`` of
``n`` occupies columns ``i * size .. (i + 1) * size``, row 0 = top of the image, 8-bit sRGB.
:func:`viewer_ready` waits for a page and returns what it found (renderer, render target, extensions).
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import select
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

__all__ = ["CHROMIUM_ENV", "INSTALL_HINT", "BrowserUnavailableError", "BrowserError", "PageError", "find_chromium",
           "Chromium", "Page", "capture_frame", "viewer_ready", "chromium_flags"]

CHROMIUM_ENV = "BTFBENCH_CHROMIUM"
INSTALL_HINT = "apt-get install -y chromium (Debian/Ubuntu), or set BTFBENCH_CHROMIUM to a Chromium or Chrome binary"
_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


class BrowserUnavailableError(OSError):
    """No Chromium to run (none found, or it does not start)."""


class BrowserError(OSError):
    """Chromium stopped answering, closed the connection or timed out."""


class PageError(RuntimeError):
    """The viewer page reported an error: ``kind`` is ``webgl`` (no WebGL2), ``limit`` (beyond the browser's
    limits), ``data`` (page files missing or damaged), ``shader`` (a compile or link error: a bug) or
    ``state`` (a frame the page cannot draw)."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


def find_chromium() -> str | None:
    """The Chromium executable: ``$BTFBENCH_CHROMIUM`` (when it is set, it must exist), else the first of
    ``chromium``, ``chromium-browser``, ``google-chrome``, ``google-chrome-stable`` on the ``PATH``; ``None``."""
    env = os.environ.get(CHROMIUM_ENV)
    if env:
        return shutil.which(env)
    for name in _NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


def chromium_flags(user_data_dir: str) -> list[str]:
    """Command-line flags of the headless browser (no network services, SwiftShader WebGL, a fresh profile)."""
    flags = ["--headless=new", "--remote-debugging-pipe", f"--user-data-dir={user_data_dir}", "--no-first-run",
             "--no-default-browser-check", "--disable-background-networking", "--disable-component-update",
             "--disable-sync", "--disable-extensions", "--disable-default-apps", "--disable-dev-shm-usage",
             "--mute-audio", "--hide-scrollbars", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
             "--disable-features=Translate,MediaRouter,OptimizationHints"]
    if hasattr(os, "geteuid") and os.geteuid() == 0:
        flags.append("--no-sandbox")      # Chromium refuses to run as root with its sandbox
    return flags


class Chromium:
    """A headless Chromium process and its CDP connection; ``with Chromium() as browser: page = browser.open(url)``.

    ``executable``: the binary (default :func:`find_chromium`); ``timeout``: seconds any one reply may take.
    """

    def __init__(self, executable: str | None = None, timeout: float = 60.0):
        exe = shutil.which(executable) if executable else find_chromium()
        if exe is None:
            raise BrowserUnavailableError(f"chromium not found{f' ({executable})' if executable else ''}: "
                                          f"{INSTALL_HINT}")
        self.timeout = float(timeout)
        self._profile = tempfile.mkdtemp(prefix="btfbench-chromium-")
        self._log = open(Path(self._profile).parent / f"{Path(self._profile).name}.log", "w+b")
        to_browser_r, to_browser_w = os.pipe()
        from_browser_r, from_browser_w = os.pipe()
        # The child's ends must become its fds 3 and 4.  No preexec_fn (which runs Python between fork and exec
        # of a multithreaded process, and the fork handlers of jax & co.): a small exec stub moves them instead,
        # from numbers above 4 so that dup2 onto 3 and 4 never meets them.
        child_r = fcntl.fcntl(to_browser_r, fcntl.F_DUPFD_CLOEXEC, 10)
        child_w = fcntl.fcntl(from_browser_w, fcntl.F_DUPFD_CLOEXEC, 10)
        os.close(to_browser_r)
        os.close(from_browser_w)
        stub = ("import os, sys; r, w = int(sys.argv[1]), int(sys.argv[2]); os.dup2(r, 3); os.dup2(w, 4); "
                "os.close(r); os.close(w); os.execv(sys.argv[3], sys.argv[3:])")
        try:
            self._process = subprocess.Popen(
                [sys.executable, "-I", "-S", "-c", stub, str(child_r), str(child_w), exe,
                 *chromium_flags(self._profile), "about:blank"],
                stdin=subprocess.DEVNULL, stdout=self._log, stderr=self._log, pass_fds=(child_r, child_w))
        except OSError as exc:
            os.close(to_browser_w)
            os.close(from_browser_r)
            self._cleanup()
            raise BrowserUnavailableError(f"{exe}: cannot start ({exc.strerror or exc}); {INSTALL_HINT}") from None
        finally:
            os.close(child_r)
            os.close(child_w)
        self._write_fd, self._read_fd = to_browser_w, from_browser_r
        self._buffer = b""
        self._next_id = 0
        self._events: list[dict] = []
        self._closed = False
        try:
            self.version = self.send("Browser.getVersion")
        except BrowserError as exc:
            self.close()
            raise BrowserUnavailableError(f"{exe} did not start: {exc}") from None

    # --- protocol ---------------------------------------------------------------------------------------
    def _log_tail(self, lines: int = 5) -> str:
        try:
            self._log.flush()
            self._log.seek(0)
            text = self._log.read().decode("utf-8", "replace")
        except (OSError, ValueError):
            return ""
        keep = [ln for ln in text.splitlines() if ln.strip() and "dbus" not in ln.lower()][-lines:]
        return " | ".join(keep)

    def _read_message(self, deadline: float, waited: float) -> dict:
        while b"\0" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0:
                raise BrowserError(f"chromium did not answer within {waited:g} s")
            ready, _, _ = select.select([self._read_fd], [], [], left)
            if not ready:
                continue
            chunk = os.read(self._read_fd, 1 << 20)
            if not chunk:
                tail = self._log_tail()
                raise BrowserError("chromium closed the connection" + (f" ({tail})" if tail else ""))
            self._buffer += chunk
        message, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(message)

    def send(self, method: str, params: dict | None = None, session: str | None = None,
             timeout: float | None = None) -> dict:
        """Send one CDP command and return its ``result``; events that arrive meanwhile are kept
        (:meth:`events`).  ``BrowserError`` for a protocol error reply or a timeout."""
        if self._closed:
            raise BrowserError("the browser is closed")
        self._next_id += 1
        mid = self._next_id
        msg = {"id": mid, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        try:
            os.write(self._write_fd, json.dumps(msg).encode("utf-8") + b"\0")
        except BrokenPipeError:
            tail = self._log_tail()
            raise BrowserError("chromium is gone" + (f" ({tail})" if tail else "")) from None
        waited = self.timeout if timeout is None else timeout
        deadline = time.monotonic() + waited
        while True:
            reply = self._read_message(deadline, waited)
            if reply.get("id") == mid:
                if "error" in reply:
                    raise BrowserError(f"{method}: {reply['error'].get('message')} {reply['error'].get('data', '')}"
                                       .strip())
                return reply.get("result", {})
            if "method" in reply:
                self._events.append(reply)

    def events(self, method: str | None = None, session: str | None = None) -> list[dict]:
        """Events received so far (``params`` of each), optionally of one ``method`` and one session."""
        return [e.get("params", {}) for e in self._events
                if (method is None or e["method"] == method) and (session is None or e.get("sessionId") == session)]

    # --- pages ------------------------------------------------------------------------------------------
    def open(self, url: str, width: int = 1400, height: int = 1000) -> "Page":
        """A new tab showing ``url`` (loaded), with a ``width`` x ``height`` CSS-pixel viewport at scale 1; the
        tab records every request it makes (:attr:`Page.requests`)."""
        target = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        page = Page(self, target, session)
        for domain in ("Page", "Runtime", "Network"):
            self.send(f"{domain}.enable", session=session)
        self.send("Emulation.setDeviceMetricsOverride",
                  {"width": int(width), "height": int(height), "deviceScaleFactor": 1, "mobile": False},
                  session=session)
        self.send("Page.navigate", {"url": url}, session=session)
        page.wait_for("document.readyState === 'complete' && location.href !== 'about:blank'")
        return page

    def close(self) -> None:
        if self._closed:
            return
        try:
            self.send("Browser.close", timeout=5.0)
        except (BrowserError, OSError):
            pass
        self._closed = True
        try:
            self._process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()
        for fd in (self._write_fd, self._read_fd):
            try:
                os.close(fd)
            except OSError:
                pass
        self._cleanup()

    def _cleanup(self) -> None:
        shutil.rmtree(self._profile, ignore_errors=True)
        try:
            self._log.close()
            os.unlink(self._log.name)
        except OSError:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class Page:
    """One tab of a :class:`Chromium`."""

    def __init__(self, browser: Chromium, target: str, session: str):
        self.browser, self.target, self.session = browser, target, session

    def evaluate(self, expression: str, timeout: float | None = None):
        """The value of the JavaScript ``expression`` (a promise is awaited), as JSON gives it.

        A thrown error or a rejected promise raises :class:`PageError`: with the viewer's ``kind`` when the
        error carries one (``{kind, message}``), else kind ``internal``."""
        wrapped = ("(async () => { try { return {ok: await (" + expression + ")}; } catch (e) { return {error: "
                   "{kind: (e && e.kind) || 'internal', message: (e && e.message) || String(e)}}; } })()")
        result = self.browser.send("Runtime.evaluate", {"expression": wrapped, "awaitPromise": True,
                                                        "returnByValue": True}, session=self.session,
                                   timeout=timeout)
        if "exceptionDetails" in result:       # a syntax error in ``expression``
            details = result["exceptionDetails"]
            text = details.get("exception", {}).get("description") or details.get("text", "error")
            raise PageError("internal", text.splitlines()[0])
        value = result.get("result", {}).get("value") or {}
        if "error" in value:
            raise PageError(value["error"]["kind"], value["error"]["message"])
        return value.get("ok")

    def wait_for(self, expression: str, timeout: float | None = None, poll: float = 0.05):
        """Poll ``expression`` until it is truthy; its value.  ``BrowserError`` after ``timeout`` seconds."""
        deadline = time.monotonic() + (self.browser.timeout if timeout is None else timeout)
        while True:
            try:
                value = self.evaluate(expression)
            except PageError:       # the document is being replaced while navigating
                value = None
            if value:
                return value
            if time.monotonic() > deadline:
                raise BrowserError(f"the page did not reach {expression!r} within "
                                   f"{self.browser.timeout if timeout is None else timeout:g} s")
            time.sleep(poll)

    def mouse_drag(self, start, end, steps: int = 8, shift: bool = False, button: str = "left") -> None:
        """Press ``button`` at ``start`` (x, y CSS pixels of the viewport), move to ``end`` in ``steps``, release;
        ``shift`` holds the Shift key throughout (real input events, as a user's)."""
        modifiers = 8 if shift else 0
        buttons = {"left": 1, "right": 2, "middle": 4}[button]

        def mouse(kind, x, y, pressed=True, **extra):
            self.browser.send("Input.dispatchMouseEvent",
                              {"type": kind, "x": float(x), "y": float(y), "modifiers": modifiers,
                               "button": "none" if kind == "mouseMoved" else button,
                               "buttons": buttons if pressed else 0, **extra}, session=self.session)

        (x0, y0), (x1, y1) = start, end
        mouse("mouseMoved", x0, y0, pressed=False)
        mouse("mousePressed", x0, y0, clickCount=1)
        for k in range(1, steps + 1):
            mouse("mouseMoved", x0 + (x1 - x0) * k / steps, y0 + (y1 - y0) * k / steps)
        mouse("mouseReleased", x1, y1, pressed=False, clickCount=1)

    @property
    def requests(self) -> list[str]:
        """URLs of every request this tab made so far (the page itself included)."""
        return [e["request"]["url"] for e in self.browser.events("Network.requestWillBeSent", self.session)]

    def exceptions(self) -> list[str]:
        """Uncaught JavaScript exceptions of this tab so far (their descriptions)."""
        out = []
        for e in self.browser.events("Runtime.exceptionThrown", self.session):
            d = e.get("exceptionDetails", {})
            out.append(d.get("exception", {}).get("description") or d.get("text", ""))
        return out

    def close(self) -> None:
        self.browser.send("Target.closeTarget", {"targetId": self.target})


def _png_of(data_url) -> bytes:
    prefix = "data:image/png;base64,"
    if not isinstance(data_url, str) or not data_url.startswith(prefix):
        raise PageError("internal", "the page returned no PNG image")
    return base64.b64decode(data_url[len(prefix):])


def viewer_ready(page: Page, timeout: float | None = None) -> dict:
    """Wait until the viewer on ``page`` is ready; its ``info`` (renderer, render target, extensions).
    :class:`PageError` with the page's own reason when it cannot render."""
    page.wait_for("window.btfViewer !== undefined || document.readyState === 'complete'", timeout)
    if not page.evaluate("window.btfViewer !== undefined"):
        raise PageError("data", "viewer.js did not load (a file of the page is missing)")
    return page.evaluate("window.btfViewer.ready.then(() => window.btfViewer.info)", timeout)


def capture_frame(index_html, state: dict, browser: Chromium | None = None,
                  timeout: float = 120.0) -> tuple[bytes, dict]:
    """``(png, info)``: the PNG bytes of one frame of the viewer page ``index_html`` (a path, opened as
    ``file://``, or an ``http://`` URL) in headless Chromium, and the page's ``info`` (``renderer``, the render
    ``target`` used, the extensions it found).  ``state``: a :class:`btfbench.gpu.webgl.ViewState` as JSON
    (``to_json()``), merged into the page's own.  Starts (and closes) a browser unless one is given."""
    url = str(index_html)
    if not url.startswith(("http://", "https://", "file://")):
        url = Path(url).resolve().as_uri()
    url = url.split("#")[0] + "#headless=1"
    own = browser is None
    browser = browser or Chromium(timeout=timeout)
    try:
        page = browser.open(url)
        try:
            viewer_ready(page, timeout)
            png = _png_of(page.evaluate(f"window.btfViewer.frame({json.dumps(state)})", timeout))
            return png, page.evaluate("window.btfViewer.info", timeout)
        finally:
            page.close()
    finally:
        if own:
            browser.close()
