"""Headless Chromium for the viewer: open the page, wait for it to connect, and take
renders through viser (``client.get_render``: the browser renders the scene and sends the
image back). Used by ``dhmlite view --screenshot`` and the tests.

Chromium is Debian's ``chromium`` package (``/usr/bin/chromium``), or any executable
named by ``$DHMLITE_CHROMIUM``; WebGL runs on SwiftShader (software), so no GPU is needed.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from dhmlite.errors import InputError

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "chrome")
CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--disable-quic",
    "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--remote-debugging-port=0",  # keeps the page open (no --screenshot: viser takes the renders)
)  # fmt: skip
#: seconds the page takes to move its camera to a new position (viser animates it)
CAMERA_SETTLE_S = 1.5


def find_chromium() -> str | None:
    """The Chromium executable: ``$DHMLITE_CHROMIUM``, else the first of
    :data:`CHROMIUM_NAMES` on ``PATH``; None where there is none."""
    env = os.environ.get("DHMLITE_CHROMIUM")
    if env:
        return env if Path(env).exists() else None
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


class HeadlessBrowser:
    """A headless Chromium showing ``url`` until :meth:`close` (a context manager).

    ``size``: the window, ``(width, height)`` pixels; renders must not exceed it."""

    def __init__(self, url: str, size: tuple[int, int] = (800, 600), executable: str | None = None):
        exe = executable or find_chromium()
        if exe is None:
            raise InputError("no Chromium found (apt-get install chromium, or set DHMLITE_CHROMIUM)",
                             "--screenshot")  # fmt: skip
        self._profile = tempfile.TemporaryDirectory(prefix="dhmlite-chromium-")
        self.proc = subprocess.Popen(
            [exe, *CHROMIUM_FLAGS, f"--user-data-dir={self._profile.name}",
             f"--window-size={size[0]},{size[1]}", url],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)  # fmt: skip

    def close(self) -> None:
        """Stop Chromium and all its helper processes (its own process group: the renderers
        outlive the main process for a moment and still write to the profile), then remove
        the profile."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        for attempt in range(20):  # the killed helpers are gone within moments
            try:
                self._profile.cleanup()
                return
            except OSError:
                if attempt == 19:
                    raise
                time.sleep(0.1)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def wait_for_client(server, timeout: float = 60.0):
    """The first client connected to the viser ``server`` (waiting up to ``timeout`` s)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        clients = server.get_clients()
        if clients:
            return next(iter(clients.values()))
        time.sleep(0.1)
    raise TimeoutError(f"no browser connected to the viewer within {timeout:g} s")


def render(client, size: tuple[int, int] = (640, 480), camera=None, fov: float = 0.7,
           timeout: float = 60.0) -> np.ndarray:
    """``(H, W, 3)`` uint8: the scene as ``client``'s page renders it now, at ``size``
    (width, height; at most the browser window's). ``camera``: ``(wxyz, position)``
    (:meth:`~dhmlite.view.scene.HandScene.camera_pose`) with a vertical field of view
    ``fov`` rad; None: the page's own camera (which moves smoothly for
    :data:`CAMERA_SETTLE_S` after a change)."""
    kw = {} if camera is None else {"wxyz": camera[0], "position": camera[1], "fov": fov}
    return client.get_render(size[1], size[0], transport_format="jpeg", timeout=timeout, **kw)


def covered_share(image: np.ndarray, background: np.ndarray | None = None, tol: int = 30) -> float:
    """The share of ``image (H, W, 3)`` uint8 pixels that differ from ``background`` (an RGB
    colour; default: the top-left pixel) by more than ``tol`` summed over the channels."""
    img = np.asarray(image, dtype=np.int32)
    bg = img[0, 0] if background is None else np.asarray(background, dtype=np.int32)
    return float((np.abs(img - bg).sum(-1) > tol).mean())


def save_png(image: np.ndarray, path: str | Path) -> Path:
    """Write ``image (H, W, 3)`` uint8 as a PNG (matplotlib's writer: no new dependency)."""
    import matplotlib.image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    matplotlib.image.imsave(path, np.ascontiguousarray(image))
    return path
