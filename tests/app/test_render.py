"""Tests of headless rendering (``torchrl_cdpp.app.render``) and pixel environments.

MUJOCO_GL is read when MuJoCo libraries are imported, so every render runs in a fresh
subprocess with the backend set beforehand.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import types
from pathlib import Path

import pytest

from torchrl_cdpp.app import render
from torchrl_cdpp.app.render import GL_BACKENDS, available_gl_backend, configure_gl_backend

# Shape of the pixels each library renders by default.
_PIXEL_SHAPES = {"cheetah-run": (240, 320, 3), "HalfCheetah-v5": (480, 480, 3)}


@pytest.fixture(scope="module")
def gl_backend() -> str:
    backend = available_gl_backend()
    if backend is None:
        pytest.skip(
            f"no headless OpenGL backend renders here (tried MUJOCO_GL={', '.join(GL_BACKENDS)}); "
            "install Debian's libegl1 + libegl-mesa0 (EGL) or libosmesa6 (OSMesa)"
        )
    return backend


def test_available_backend_is_a_known_one(gl_backend: str) -> None:
    assert gl_backend in GL_BACKENDS


def test_bogus_backend_does_not_render() -> None:
    assert not render.probe_gl_backend("no-such-backend")


def test_configure_keeps_the_users_choice(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert configure_gl_backend() == "osmesa"


def test_configure_warns_when_too_late(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setitem(sys.modules, "dm_control._render", types.ModuleType("dm_control._render"))
    with pytest.warns(RuntimeWarning, match="already imported"):
        assert configure_gl_backend() is None


@pytest.mark.parametrize("name", list(_PIXEL_SHAPES))
def test_pixel_env_renders_frames(gl_backend: str, name: str, tmp_path: Path) -> None:
    script = (
        "import json\n"
        "from torchrl_cdpp.app.envs import make_env\n"
        f"td = make_env({name!r}, from_pixels=True, seed=0).rollout(2)\n"
        "px = td['next', 'pixels']\n"
        "print(json.dumps({'shape': list(px.shape[1:]), 'dtype': str(px.dtype),\n"
        "    'mean': px.float().mean().item(), 'obs_dim': td['observation'].shape[-1]}))\n"
    )
    env = dict(os.environ, MUJOCO_GL=gl_backend, PYOPENGL_PLATFORM=gl_backend)
    result = subprocess.run(
        [sys.executable, "-c", script],
        env=env,
        cwd=tmp_path,  # MuJoCo writes MUJOCO_LOG.TXT into the cwd
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    frame = json.loads(result.stdout.strip().splitlines()[-1])
    assert frame["shape"] == list(_PIXEL_SHAPES[name]) and frame["dtype"] == "torch.uint8"
    assert frame["mean"] > 0, "rendered frames are black"
    assert frame["obs_dim"] == 17, "the state observation must be kept beside the pixels"
