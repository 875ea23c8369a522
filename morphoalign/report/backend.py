"""Detecting an off-screen OpenGL path for VTK without risking the run.

A broken GL stack can abort the process (segfault, ``abort()`` in a driver)
rather than raise, so the first render is tried in a child process. Only if
it succeeds does the report render meshes in-process.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from dataclasses import dataclass
from functools import lru_cache

#: Render-window classes tried in order when the user has not chosen one:
#: EGL (GPU or Mesa, no X server) then OSMesa (pure software).
WINDOW_CLASSES = ("vtkEGLRenderWindow", "vtkOSOpenGLRenderWindow")

_ENV = "VTK_DEFAULT_OPENGL_WINDOW"

_PROBE = r"""
import sys
import pyvista as pv
pl = pv.Plotter(off_screen=True, window_size=(48, 48))
pl.set_background("black")
pl.add_mesh(pv.Sphere(), color="white")
pl.render()
img = pl.screenshot(return_img=True)
name = pl.ren_win.GetClassName()
pl.close()
if img is None or float(img.std()) == 0.0:
    print("BLANK " + name)
    sys.exit(3)
print("OK " + name)
"""


@dataclass(frozen=True)
class RenderBackend:
    """Outcome of the off-screen rendering probe.

    Attributes
    ----------
    available : bool
        True when a child process rendered a non-blank picture.
    window : str
        The VTK render-window class that worked (empty when none did).
    reason : str
        Why rendering is unavailable (one line), or a short description of
        the backend that works.
    """

    available: bool
    window: str
    reason: str


def _try_window(window: str, timeout: float) -> tuple[bool, str]:
    env = dict(os.environ)
    env[_ENV] = window
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _PROBE],
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
    except subprocess.TimeoutExpired:
        return False, f"{window}: test render did not finish within {timeout:g} s"
    except OSError as exc:
        return False, f"{window}: could not start the test render ({exc})"
    out = proc.stdout.strip().splitlines()
    last = out[-1] if out else ""
    if proc.returncode == 0 and last.startswith("OK"):
        return True, last[3:].strip() or window
    if proc.returncode < 0:
        try:
            sig = signal.Signals(-proc.returncode).name
        except ValueError:
            sig = f"signal {-proc.returncode}"
        return False, f"{window}: the GL stack crashed the test render ({sig})"
    if last.startswith("BLANK"):
        return False, f"{window}: the test render came back blank"
    err = [line for line in proc.stderr.strip().splitlines() if line.strip()]
    detail = err[-1].strip() if err else f"exit status {proc.returncode}"
    return False, f"{window}: {detail[:200]}"


@lru_cache(maxsize=1)
def probe_offscreen(timeout: float = 60.0) -> RenderBackend:
    """Find a working off-screen VTK render window, once per process.

    Tries the class named by ``VTK_DEFAULT_OPENGL_WINDOW`` when set, then
    EGL and OSMesa, each in a child process that renders a sphere into a
    48 x 48 buffer. On success the working class is written to
    ``VTK_DEFAULT_OPENGL_WINDOW`` for this process (before pyvista creates
    a window), so the in-process renders use the path that was tested.

    Returns
    -------
    RenderBackend
        Never raises; failures are described in ``reason``.
    """
    chosen = os.environ.get(_ENV)
    candidates = ((chosen,) if chosen else ()) + tuple(w for w in WINDOW_CLASSES if w != chosen)
    reasons = []
    for window in candidates:
        ok, message = _try_window(window, timeout)
        if ok:
            os.environ[_ENV] = window
            return RenderBackend(available=True, window=window, reason=f"off-screen rendering via {message}")
        reasons.append(message)
    return RenderBackend(
        available=False,
        window="",
        reason="no off-screen OpenGL backend: " + "; ".join(reasons),
    )
