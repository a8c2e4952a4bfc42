"""Gymnasium tasks that misbehave as real ones sometimes do, registered for the fault tests.

``register_hostile_envs()`` adds them to Gymnasium's registry of this process (the tests run
the app in-process, so the app finds them by name as it finds any Gymnasium id).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

NAN_OBSERVATIONS = "HostileNaNObservations-v0"
NO_TIME_LIMIT = "HostileNoTimeLimit-v0"
RESET_RAISES = "HostileResetRaises-v0"
MATRIX_ACTIONS = "HostileMatrixActions-v0"


class _Point(gym.Env):
    """A 3-dimensional point pushed by a 1-dimensional action; the reward is minus its norm."""

    observation_space = spaces.Box(-np.inf, np.inf, (3,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(
        self, nan_after: int | None = None, reset_raises: bool = False, step_reward: bool = False
    ) -> None:
        self.nan_after, self.reset_raises, self.steps = nan_after, reset_raises, 0
        self.step_reward = step_reward  # 1 per step: an episode's return is its length
        self.state = np.zeros(3, np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if self.reset_raises:
            raise RuntimeError("sensor offline")
        self.steps = 0
        self.state = self.np_random.normal(size=3).astype(np.float32)
        return self.state.copy(), {}

    def step(self, action):
        self.steps += 1
        self.state = (0.9 * self.state + 0.1 * float(action[0])).astype(np.float32)
        obs = self.state.copy()
        if self.nan_after is not None and self.steps > self.nan_after:
            obs[0] = np.nan
        reward = 1.0 if self.step_reward else -float(np.linalg.norm(self.state))
        return obs, reward, False, False, {}


class _MatrixActions(_Point):
    """The point with its actions as a 2 x 2 matrix, which no policy here can output."""

    action_space = spaces.Box(-1.0, 1.0, (2, 2), np.float32)


def register_hostile_envs() -> None:
    """Registers the tasks (once per process); none has a time limit of its own."""
    if NAN_OBSERVATIONS in gym.registry:
        return
    gym.register(NAN_OBSERVATIONS, entry_point=_Point, kwargs={"nan_after": 150})
    gym.register(NO_TIME_LIMIT, entry_point=_Point, kwargs={"step_reward": True})
    gym.register(RESET_RAISES, entry_point=_Point, kwargs={"reset_raises": True})
    gym.register(MATRIX_ACTIONS, entry_point=_MatrixActions)
