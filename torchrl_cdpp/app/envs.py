"""Environment factory: one task name in, a ready-to-train TorchRL environment out.

DM Control tasks are named ``domain-task`` (``cheetah-run``, ``ball_in_cup-catch``) and
Gymnasium tasks by their registered id (``HalfCheetah-v5``), so the backend is inferred
from the name alone. DM Control and Gymnasium are imported lazily, inside the functions
that need them, and TorchRL only when an environment is built.

Example:
    >>> from torchrl_cdpp.app.envs import infer_backend
    >>> infer_backend("cheetah-run"), infer_backend("Pendulum-v1")
    ('dm_control', 'gym')
"""

from __future__ import annotations

import difflib
import functools
import math
import re
from typing import TYPE_CHECKING

from torchrl_cdpp.app.render import configure_gl_backend
from torchrl_cdpp.app.settings import ConfigError, fail, one_line

if TYPE_CHECKING:
    from torchrl.envs import EnvBase, TransformedEnv

__all__ = [
    "BACKENDS",
    "check_env_name",
    "check_gym_spaces",
    "env_from_config",
    "infer_backend",
    "make_env",
    "task_sizes",
]

#: Concrete backends; ``"auto"`` is also accepted wherever a backend is chosen.
BACKENDS: tuple[str, ...] = ("dm_control", "gym")

# Every Gymnasium id ends in a version suffix; DM Control names never do.
_GYM_VERSION = re.compile(r"-v\d+$")

# Shown in error messages; all are tasks of the DM Control suite.
_DM_CONTROL_EXAMPLES = ("cheetah-run", "walker-walk", "hopper-hop", "reacher-easy")
_GYM_EXAMPLES = ("HalfCheetah-v5", "Pendulum-v1", "LunarLanderContinuous-v3")

# Observation entries that are for video only and never reach the networks.
_PIXELS_KEY = "pixels"


@functools.cache
def _dm_control_tasks() -> frozenset[str]:
    """All DM Control suite tasks as ``domain-task`` names (the suite list never changes)."""
    from dm_control import suite

    return frozenset(f"{domain}-{task}" for domain, task in suite.ALL_TASKS)


def _gym_ids() -> frozenset[str]:
    """All ids in Gymnasium's registry (not cached: plugins may register more later)."""
    import gymnasium

    return frozenset(gymnasium.registry)


def _close_match(name: str) -> str | None:
    """Best guess at the task the user meant, compared case-insensitively."""
    by_lower = {task.lower(): task for task in _dm_control_tasks() | _gym_ids()}
    matches = difflib.get_close_matches(name.lower(), list(by_lower), n=1, cutoff=0.6)
    return by_lower[matches[0]] if matches else None


def _invalid_name_message(name: object, reason: str) -> str:
    """One-line message that names the config key, the value and how to name tasks."""
    hint = ""
    if isinstance(name, str) and name:
        match = _close_match(name)
        if match is not None and match != name:
            hint = f" (did you mean {match!r}?)"
    dm_examples = ", ".join(_DM_CONTROL_EXAMPLES)
    gym_examples = ", ".join(_GYM_EXAMPLES)
    return (
        f"env.name={name!r} is invalid: {reason}{hint}. Name DM Control tasks as "
        f"'domain-task' (e.g. {dm_examples}) and Gymnasium tasks by their registered id "
        f"with a version suffix (e.g. {gym_examples})"
    )


def infer_backend(name: str) -> str:
    """Return ``"dm_control"`` or ``"gym"`` for a task name, or raise :class:`ConfigError`.

    Example:
        >>> infer_backend("ball_in_cup-catch")
        'dm_control'
        >>> infer_backend("HalfCheetah-v5")
        'gym'
        >>> infer_backend("cheetah-runn")
        Traceback (most recent call last):
        ...
        torchrl_cdpp.app.settings.ConfigError: env.name='cheetah-runn' is invalid: unknown task (did you mean 'cheetah-run'?)...
    """
    if isinstance(name, str):
        if _GYM_VERSION.search(name):
            if name in _gym_ids():
                return "gym"
        elif name in _dm_control_tasks():
            return "dm_control"
    raise ConfigError(_invalid_name_message(name, "unknown task"))


def check_env_name(name: str, backend: str = "auto") -> str:
    """Return the concrete backend for ``name`` once it is known to exist there.

    ``backend="auto"`` infers it; an explicit backend must hold the task. Nothing is built,
    so this is cheap enough for config validation.

    Example:
        >>> check_env_name("walker-walk", "dm_control")
        'dm_control'
        >>> check_env_name("walker-walk", "gym")
        Traceback (most recent call last):
        ...
        torchrl_cdpp.app.settings.ConfigError: env.name='walker-walk' is invalid: not a Gymnasium id...
    """
    if backend == "auto":
        return infer_backend(name)
    if backend == "dm_control":
        if isinstance(name, str) and name in _dm_control_tasks():
            return backend
        raise ConfigError(_invalid_name_message(name, "not a DM Control task"))
    if backend == "gym":
        if isinstance(name, str) and name in _gym_ids():
            return backend
        raise ConfigError(_invalid_name_message(name, "not a Gymnasium id"))
    fail("env.backend", backend, "must be one of " + ", ".join(map(repr, ("auto", *BACKENDS))))


_UNSUPPORTED = "CDPP and the baselines here need"


def check_gym_spaces(name: str, observation_space, action_space) -> tuple[int, int]:
    """``(observation size, action size)`` of Gymnasium spaces the app can train on.

    The actions must be a bounded continuous ``Box``; the observations a vector ``Box`` (or a
    ``Dict`` of them): image observations are refused, as the networks take state vectors.

    Example:
        >>> from gymnasium import spaces
        >>> check_gym_spaces("CartPole-v1", spaces.Box(-1, 1, (4,)), spaces.Discrete(2))
        Traceback (most recent call last):
        ...
        torchrl_cdpp.app.settings.ConfigError: env.name='CartPole-v1' is invalid: CDPP and the baselines here need a continuous Box action space; CartPole-v1 has Discrete(2)
    """
    import numpy as np
    from gymnasium import spaces

    if not isinstance(action_space, spaces.Box):
        raise ConfigError(
            f"env.name={name!r} is invalid: {_UNSUPPORTED} a continuous Box action space; "
            f"{name} has {action_space}"
        )
    if len(action_space.shape) != 1 or action_space.shape[0] == 0:
        raise ConfigError(
            f"env.name={name!r} is invalid: the action space must be a vector Box of at least one "
            f"action (shape (n,), n >= 1), as the actor outputs one vector; {name} has shape "
            f"{action_space.shape}"
        )
    if not (np.isfinite(action_space.low).all() and np.isfinite(action_space.high).all()):
        raise ConfigError(
            f"env.name={name!r} is invalid: the action space must be bounded (finite low and "
            f"high), because actions are scaled to the bounds; {name} has {action_space}"
        )
    parts = (
        list(observation_space.spaces.values())
        if isinstance(observation_space, spaces.Dict)
        else [observation_space]
    )
    for part in parts:
        if not isinstance(part, spaces.Box) or len(part.shape) > 1:
            raise ConfigError(
                f"env.name={name!r} is invalid: {_UNSUPPORTED} state-vector observations, "
                f"but {name}'s are {observation_space} (pixel observations are not supported)"
            )
    n_obs = sum(max(int(np.prod(part.shape)), 1) for part in parts)
    return n_obs, int(np.prod(action_space.shape))


def task_sizes(name: str, backend: str = "auto") -> tuple[int, int]:
    """``(observation size, action size)`` of a task, from its library's own specs.

    Builds the library environment (cheap, no TorchRL wrapper) to read its spaces, and refuses
    a task the app cannot train on (:func:`check_gym_spaces`) or cannot build, with a one-line
    :class:`ConfigError` naming ``env.name``.

    Example:
        >>> task_sizes("Pendulum-v1"), task_sizes("cheetah-run")
        ((3, 1), (17, 6))
    """
    import numpy as np

    resolved = check_env_name(name, backend)
    try:
        if resolved == "dm_control":
            from dm_control import suite

            domain, task = name.split("-", 1)
            env = suite.load(domain, task)
            try:
                specs = env.observation_spec().values()
                n_obs = sum(max(int(np.prod(spec.shape)), 1) for spec in specs)
                return n_obs, int(np.prod(env.action_spec().shape))
            finally:
                env.close()
        import gymnasium

        env = gymnasium.make(name)
    except ValueError as err:  # the library's own refusal, in its words
        raise ConfigError(str(err)) from None
    except Exception as err:  # a missing extra (Box2D), a broken plugin: named, on one line
        raise ConfigError(
            f"env.name={name!r} is invalid: it cannot be built here ({one_line(err, named=True)})"
        ) from None
    try:
        return check_gym_spaces(name, env.observation_space, env.action_space)
    finally:
        env.close()


#: The camera that follows the agent in Gymnasium's MuJoCo models (``mode="trackcom"``).
GYM_TRACKING_CAMERA = "track"


def _is_gym_mujoco(name: str) -> bool:
    """Whether a Gymnasium id is a MuJoCo task (its entry point subclasses ``MujocoEnv``)."""
    import gymnasium
    from gymnasium.envs.registration import load_env_creator

    try:
        from gymnasium.envs.mujoco import MujocoEnv
    except ImportError:  # gymnasium without its mujoco extra
        return False
    creator = gymnasium.spec(name).entry_point
    if isinstance(creator, str):
        creator = load_env_creator(creator)
    return isinstance(creator, type) and issubclass(creator, MujocoEnv)


def _gym_pixel_kwargs(name: str) -> dict:
    """``gymnasium.make`` options for pixels: MuJoCo tasks render through the tracking camera.

    Gymnasium's default view of some tasks is a fixed free camera (HalfCheetah-v5 and Ant-v5:
    ``{"distance": 4.0}``), which the agent runs out of within seconds. Their models have a
    camera named ``"track"`` that follows the agent; a model without one keeps Gymnasium's
    default view (MuJoCo resolves the missing name to the free camera).
    """
    return {"camera_name": GYM_TRACKING_CAMERA} if _is_gym_mujoco(name) else {}


def _make_base_env(name: str, backend: str, frame_skip: int, from_pixels: bool) -> EnvBase:
    """The library environment on the CPU, before any of our transforms."""
    from torchrl.envs import DMControlEnv, GymEnv

    # Pixels are kept beside the state: they feed videos, while the policy still acts on state.
    pixels = {"from_pixels": True, "pixels_only": False} if from_pixels else {}
    if backend == "dm_control":
        # TorchRL renders DM Control's camera 0, which tracks the agent in the suite's
        # locomotion models (cheetah, walker, hopper: mode="trackcom").
        domain, task = name.split("-", 1)
        return DMControlEnv(domain, task, device="cpu", frame_skip=frame_skip, **pixels)
    if from_pixels:
        pixels.update(_gym_pixel_kwargs(name))
    return GymEnv(name, device="cpu", frame_skip=frame_skip, **pixels)


def _check_action_spec(env: EnvBase, name: str) -> None:
    """Reject tasks whose actions a squashed Gaussian-style actor cannot produce."""
    from torchrl.data import Bounded

    spec = env.action_spec
    if spec.domain != "continuous":
        raise ConfigError(
            f"env.name={name!r} is invalid: only continuous-action tasks are supported "
            f"(a Box action space), but its action spec is {type(spec).__name__}"
        )
    bounded = isinstance(spec, Bounded) and all(
        math.isfinite(v) for v in (*spec.space.low.flatten(), *spec.space.high.flatten())
    )
    if not bounded:
        raise ConfigError(
            f"env.name={name!r} is invalid: the action space must be bounded "
            "(finite low and high), because actions are scaled to the bounds"
        )


def _observation_parts(env: EnvBase) -> list:
    """Observation leaves in spec order, pixels excluded."""
    keys = env.observation_spec.keys(include_nested=True, leaves_only=True)
    return [key for key in keys if key != _PIXELS_KEY]


def make_env(
    name: str,
    *,
    backend: str = "auto",
    seed: int | None = None,
    frame_skip: int = 1,
    max_episode_steps: int | None = None,
    from_pixels: bool = False,
) -> TransformedEnv:
    """Build a task as a TorchRL env with a float ``"observation"`` and bounded actions.

    Transforms, in order: float64 to float32 (observations and actions), all state entries
    concatenated into ``"observation"`` in spec order, a step counter (truncating at
    ``max_episode_steps`` agent steps, i.e. after frame skip, when given; the task's own time
    limit still applies), the running episode return ``"episode_reward"`` and ``"is_init"``.

    ``from_pixels=True`` adds a ``"pixels"`` entry for videos; it needs a headless OpenGL
    backend, chosen here via :func:`torchrl_cdpp.app.render.configure_gl_backend`.

    Example:
        >>> env = make_env("cheetah-run", seed=0)
        >>> env.observation_spec["observation"].shape, env.action_spec.shape
        (torch.Size([17]), torch.Size([6]))
        >>> env.rollout(3)["next", "step_count"].squeeze(-1).tolist()
        [1, 2, 3]
    """
    from torchrl.envs import (
        CatTensors,
        Compose,
        DoubleToFloat,
        InitTracker,
        RewardSum,
        StepCounter,
        TransformedEnv,
    )

    if not isinstance(frame_skip, int) or frame_skip < 1:
        fail("env.frame_skip", frame_skip, "must be an integer >= 1")
    if max_episode_steps is not None and (
        not isinstance(max_episode_steps, int) or max_episode_steps < 1
    ):
        fail("env.max_episode_steps", max_episode_steps, "must be None or an integer >= 1")
    if from_pixels:
        # Must run before DM Control is first imported (check_env_name imports it).
        configure_gl_backend()

    resolved = check_env_name(name, backend)
    base = _make_base_env(name, resolved, frame_skip, from_pixels)
    try:
        _check_action_spec(base, name)
    except ValueError:
        base.close()
        raise

    # Cast first, so that parts of mixed float precision concatenate as float32.
    transforms = [DoubleToFloat()]
    parts = _observation_parts(base)
    if parts != ["observation"]:
        transforms.append(
            CatTensors(
                in_keys=parts,
                out_key="observation",
                del_keys=True,
                sort=False,  # keep the library's order, which is stable per task
                unsqueeze_if_oor=True,  # scalar entries become length-1 vectors
            )
        )
    transforms += [StepCounter(max_steps=max_episode_steps), RewardSum(), InitTracker()]
    env = TransformedEnv(base, Compose(*transforms))
    if seed is not None:
        env.set_seed(seed)
    return env


def env_from_config(cfg, seed: int, *, from_pixels: bool = False) -> EnvBase:
    """One environment of ``cfg.env`` (training, evaluation and video all build it this way).

    Raises:
        ConfigError: the task is not one the app trains on, or its library failed to build or
            reset it (the library's own exception, named on one line).
        ValueError: the library's own, raised as it is.
    """
    try:
        return make_env(
            cfg.env.name,
            backend=cfg.env.backend,
            seed=seed,
            frame_skip=cfg.env.frame_skip,
            max_episode_steps=cfg.env.max_episode_steps,
            from_pixels=from_pixels,
        )
    except ValueError:
        raise
    except Exception as err:  # noqa: BLE001 - a simulator raises what it likes
        raise ConfigError(
            f"env.name={cfg.env.name!r}: the environment failed to start "
            f"({one_line(err, named=True)})"
        ) from err
