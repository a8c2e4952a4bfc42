"""Headless OpenGL backend discovery for MuJoCo rendering (videos of evaluation episodes).

MuJoCo-based libraries pick their OpenGL backend from ``MUJOCO_GL`` when they are first
imported (DM Control when ``dm_control`` is imported, PyOpenGL from ``PYOPENGL_PLATFORM``),
so a backend can neither be tested nor switched inside a process that already rendered.
Each candidate is therefore probed in a fresh subprocess.

Example:
    >>> from torchrl_cdpp.app.render import GL_BACKENDS
    >>> GL_BACKENDS
    ('egl', 'osmesa')
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys
import tempfile
import warnings

__all__ = [
    "GL_BACKENDS",
    "available_gl_backend",
    "configure_gl_backend",
    "probe_gl_backend",
    "quiet_simulators",
]

#: Headless backends, in order of preference: EGL is GPU-capable and also has a Mesa
#: software fallback; OSMesa is CPU-only and slower, but needs no EGL display.
GL_BACKENDS: tuple[str, ...] = ("egl", "osmesa")

# Modules that freeze the OpenGL backend choice when imported; setting MUJOCO_GL after
# them has no effect in this process.
_GL_LOCKING_MODULES = ("dm_control._render", "OpenGL")

_PROBE_MARKER = "TORCHRL_CDPP_RENDER_OK"

# Renders one small frame through both code paths we use: DM Control's own renderer
# and Gymnasium's MuJoCo renderer. Frames must be non-empty images, not just no error.
_PROBE_SCRIPT = f"""
import numpy as np
from dm_control import suite

env = suite.load("cheetah", "run")
env.reset()
frame = env.physics.render(height=32, width=32, camera_id=0)
assert frame.shape == (32, 32, 3) and frame.any(), frame.shape

import gymnasium as gym

genv = gym.make("HalfCheetah-v5", render_mode="rgb_array", width=32, height=32)
genv.reset(seed=0)
gframe = genv.render()
assert gframe.shape == (32, 32, 3) and np.asarray(gframe).any(), gframe.shape
genv.close()
print("{_PROBE_MARKER}", flush=True)
"""


def probe_gl_backend(backend: str, *, timeout: float = 120.0) -> bool:
    """Return whether MuJoCo can render an offscreen frame with ``MUJOCO_GL=backend``.

    Runs in a subprocess, so it is safe to call after MuJoCo libraries were imported here.
    Success is read from a marker printed after both frames rendered, not from the exit
    code, because DM Control's EGL teardown may print errors at interpreter exit.

    Example:
        >>> probe_gl_backend("not-a-backend")
        False
    """
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
    # A scratch cwd, because MuJoCo writes MUJOCO_LOG.TXT where it runs.
    with tempfile.TemporaryDirectory() as scratch:
        try:
            result = subprocess.run(
                [sys.executable, "-c", _PROBE_SCRIPT],
                env=env,
                cwd=scratch,
                capture_output=True,
                text=True,
                timeout=timeout,
                check=False,
            )
        except subprocess.TimeoutExpired:
            return False
    return _PROBE_MARKER in result.stdout


@functools.cache
def available_gl_backend() -> str | None:
    """Return the first headless backend of :data:`GL_BACKENDS` that renders, else ``None``.

    The answer is cached for the life of the process (each probe takes a few seconds).

    Example:
        >>> available_gl_backend() in ("egl", "osmesa", None)  # doctest: +SKIP
        True
    """
    for backend in GL_BACKENDS:
        if probe_gl_backend(backend):
            return backend
    return None


def configure_gl_backend() -> str | None:
    """Point ``MUJOCO_GL`` at a working headless backend unless the user already chose one.

    Call it before anything imports ``dm_control`` (including
    :func:`torchrl_cdpp.app.envs.infer_backend`) when pixels are needed. Returns the backend in
    force, or ``None`` when none renders (or when it is too late to choose one).

    Example:
        >>> configure_gl_backend()  # doctest: +SKIP
        'egl'
    """
    chosen = os.environ.get("MUJOCO_GL")
    if chosen:
        return chosen
    locked = [name for name in _GL_LOCKING_MODULES if name in sys.modules]
    if locked:
        warnings.warn(
            f"MUJOCO_GL is unset but {', '.join(locked)} is already imported, so the OpenGL "
            "backend can no longer be chosen in this process; rendering may fail. Set "
            "MUJOCO_GL=egl (or osmesa) in the environment before starting.",
            RuntimeWarning,
            stacklevel=2,
        )
        return None
    backend = available_gl_backend()
    if backend is not None:
        os.environ["MUJOCO_GL"] = backend
        # PyOpenGL must agree with MuJoCo, or EGL/OSMesa contexts cannot be created.
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend


def quiet_simulators(video: bool) -> str | None:
    """Prepares the simulators of an entry point: OpenGL for videos, or none; no info logs.

    With ``video``, :func:`configure_gl_backend` (its answer is returned: ``None`` when nothing
    renders here). Without, ``MUJOCO_GL=disable`` unless set: DM Control would otherwise try
    GLFW and warn that no display exists. Either way absl's info logs (DM Control's) are muted.
    Call it before anything imports ``dm_control``.
    """
    import logging

    backend = None
    if video:
        backend = configure_gl_backend()
    else:
        os.environ.setdefault("MUJOCO_GL", "disable")
    logging.getLogger("absl").setLevel(logging.ERROR)
    return backend
