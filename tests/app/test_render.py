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


@pytest.mark.parametrize(
    ("renders", "expected"), [({"egl", "osmesa"}, "egl"), ({"osmesa"}, "osmesa"), (set(), None)]
)
def test_configure_picks_the_first_backend_that_renders(
    monkeypatch: pytest.MonkeyPatch, renders: set[str], expected: str | None
) -> None:
    # Unset, and nothing that freezes the choice imported yet. Which backends render is decided
    # here (a stand-in probe), so the choice itself is under test, on any machine.
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    for name in render._GL_LOCKING_MODULES:
        monkeypatch.delitem(sys.modules, name, raising=False)
    probed: list[str] = []

    def probe(backend: str, **_) -> bool:
        probed.append(backend)
        return backend in renders

    monkeypatch.setattr(render, "probe_gl_backend", probe)
    render.available_gl_backend.cache_clear()  # a cached real answer would hide the stand-in
    try:
        assert configure_gl_backend() == expected
    finally:
        render.available_gl_backend.cache_clear()
    # In order of preference, stopping at the first that renders.
    assert probed == list(
        GL_BACKENDS[: GL_BACKENDS.index(expected) + 1] if expected else GL_BACKENDS
    )
    if expected is None:
        assert "MUJOCO_GL" not in os.environ and "PYOPENGL_PLATFORM" not in os.environ
    else:  # MuJoCo and PyOpenGL must agree
        assert os.environ["MUJOCO_GL"] == os.environ["PYOPENGL_PLATFORM"] == expected


def test_configure_keeps_pyopengls_platform_if_set(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setenv("PYOPENGL_PLATFORM", "osmesa")
    for name in render._GL_LOCKING_MODULES:
        monkeypatch.delitem(sys.modules, name, raising=False)
    monkeypatch.setattr(render, "probe_gl_backend", lambda backend, **_: backend == "egl")
    render.available_gl_backend.cache_clear()
    try:
        assert configure_gl_backend() == "egl"
    finally:
        render.available_gl_backend.cache_clear()
    assert (os.environ["MUJOCO_GL"], os.environ["PYOPENGL_PLATFORM"]) == ("egl", "osmesa")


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


def _run(script: str, gl_backend: str, cwd: Path, *args: str) -> dict:
    """Runs ``script`` in a fresh interpreter with the backend set; returns its last JSON line."""
    env = dict(os.environ, MUJOCO_GL=gl_backend, PYOPENGL_PLATFORM=gl_backend)
    result = subprocess.run(
        [sys.executable, "-c", script, *args],
        env=env,
        cwd=cwd,  # MuJoCo writes MUJOCO_LOG.TXT into the cwd
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


# Renders, through the env the app builds, a still frame with the agent placed at root x, once
# shown and once with its geoms moved to a geom group the renderer hides (the same floor,
# without the agent), and prints the fraction of pixels that differ: the agent's share of the
# frame. With "plain" instead of "app", TorchRL's plain GymEnv renders: Gymnasium's default view.
_FOLLOW_SCRIPT = """
import json, sys
import numpy as np
import torch
from torchrl.envs import GymEnv, TransformedEnv
from torchrl_cdpp.app.envs import make_env

name = sys.argv[1]

def handles(env):
    base = env.base_env._env
    if name.endswith("-v5"):
        sim = base.unwrapped
        def place(x):
            qpos = sim.init_qpos.copy()
            qpos[0] = x
            sim.set_state(qpos, np.zeros_like(sim.init_qvel))
        return sim.model, place
    physics = base.physics
    def place(x):
        with physics.reset_context():
            physics.data.qpos[:] = 0
            physics.data.qvel[:] = 0
            physics.data.qpos[0] = x
    return physics.model, place

def still_frame(env, place, x):
    td = env.reset()
    place(x)
    td["action"] = torch.zeros(env.action_spec.shape)
    return env.step(td)["next", "pixels"].numpy().astype(int)

def agent_share(env, x):
    model, place = handles(env)
    shown = still_frame(env, place, x)
    groups = model.geom_group.copy()
    model.geom_group[model.geom_bodyid != 0] = 5  # the default scene shows groups 0-2
    hidden = still_frame(env, place, x)
    model.geom_group[:] = groups
    return float((np.abs(shown - hidden).sum(-1) > 30).mean())

# One env per process: a second MuJoCo renderer in the same process may take over the GL context.
out = {}
if sys.argv[2] == "app":
    env = make_env(name, from_pixels=True, seed=0)
    td = env.rollout(2)  # first, on the freshly seeded env: what the app's pixel env gives
    px = td["next", "pixels"]
    out["pixels"] = {"shape": list(px.shape[1:]), "dtype": str(px.dtype),
                     "mean": px.float().mean().item(), "obs_dim": td["observation"].shape[-1]}
else:
    env = TransformedEnv(GymEnv(name, from_pixels=True, pixels_only=False))
out["share"] = {x: agent_share(env, x) for x in (0.0, 5.0, 20.0)}
print(json.dumps(out))
"""


@pytest.mark.slow  # renders in subprocesses, several seconds each
@pytest.mark.parametrize("name", list(_PIXEL_SHAPES))
def test_pixel_envs_render_frames_that_follow_the_agent_far_along_x(
    gl_backend: str, name: str, tmp_path: Path
) -> None:
    out = _run(_FOLLOW_SCRIPT, gl_backend, tmp_path, name, "app")
    frame = out["pixels"]
    assert frame["shape"] == list(_PIXEL_SHAPES[name]) and frame["dtype"] == "torch.uint8"
    assert frame["mean"] > 0, "rendered frames are black"
    assert frame["obs_dim"] == 17, "the state observation must be kept beside the pixels"
    share = out["share"]
    # The cheetah covers a few percent of the frame wherever it is: the camera follows it.
    for x in ("0.0", "5.0", "20.0"):
        assert share[x] > 0.01, f"{name}: the agent is out of the frame at x={x} ({share})"
    if name == "HalfCheetah-v5":
        # Gymnasium's default view (a fixed free camera) sees it at the origin, not at x=20:
        # the check above would fail with that camera.
        default = _run(_FOLLOW_SCRIPT, gl_backend, tmp_path, name, "plain")["share"]
        assert default["0.0"] > 0.01 and default["20.0"] == 0.0, default


@pytest.mark.slow  # renders in subprocesses, several seconds each
def test_a_mujoco_model_without_a_tracking_camera_keeps_the_default_view(
    gl_backend: str, tmp_path: Path
) -> None:
    # Reacher's model has no camera named "track": MuJoCo resolves it to the free camera (-1).
    script = (
        "import json\n"
        "from torchrl_cdpp.app.envs import make_env\n"
        "env = make_env('Reacher-v5', from_pixels=True, seed=0)\n"
        "px = env.rollout(2)['next', 'pixels']\n"
        "camera = env.base_env._env.unwrapped.mujoco_renderer.camera_id\n"
        "print(json.dumps({'mean': px.float().mean().item(), 'camera': camera}))\n"
    )
    out = _run(script, gl_backend, tmp_path)
    assert out["mean"] > 0 and out["camera"] == -1
