"""Tests of the environment factory ``torchrl_cdpp.app.envs``."""

from __future__ import annotations

import pytest
import torch
from torchrl.data import Bounded
from torchrl.envs import CatTensors

from torchrl_cdpp.app.envs import check_env_name, infer_backend, make_env


@pytest.fixture(scope="module", autouse=True)
def _scratch_cwd(tmp_path_factory: pytest.TempPathFactory):
    # MuJoCo writes its warnings to MUJOCO_LOG.TXT in the cwd; keep the checkout clean.
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(tmp_path_factory.mktemp("cwd"))
        yield


@pytest.fixture(scope="module")
def cheetah(_scratch_cwd):
    env = make_env("cheetah-run", seed=0)
    yield env
    env.close()


@pytest.mark.parametrize(
    "name", ["cheetah-run", "walker-walk", "hopper-hop", "reacher-easy", "ball_in_cup-catch"]
)
def test_infer_backend_dm_control(name: str) -> None:
    assert infer_backend(name) == "dm_control"


@pytest.mark.parametrize("name", ["HalfCheetah-v5", "Pendulum-v1", "LunarLanderContinuous-v3"])
def test_infer_backend_gym(name: str) -> None:
    assert infer_backend(name) == "gym"


@pytest.mark.parametrize("name", ["cheetah-sprint", "Pendulum-v9", "foo", "", "cheetah"])
def test_unknown_name_raises_naming_the_key(name: str) -> None:
    with pytest.raises(ValueError, match=r"env\.name=.* is invalid: .*domain-task.*version"):
        infer_backend(name)


def test_unknown_name_suggests_close_match() -> None:
    with pytest.raises(ValueError, match="did you mean 'cheetah-run'"):
        infer_backend("cheetah-runn")


def test_explicit_backend_must_hold_the_task() -> None:
    with pytest.raises(ValueError, match=r"env\.name='walker-walk' is invalid: not a Gymnasium"):
        check_env_name("walker-walk", "gym")


def test_explicit_backend_must_be_known() -> None:
    with pytest.raises(ValueError, match=r"env\.backend='brax' is invalid: must be one of"):
        check_env_name("walker-walk", "brax")


def test_dm_control_observation_is_one_float_vector(cheetah) -> None:
    obs = cheetah.reset()["observation"]
    assert obs.shape == (17,) and obs.dtype == torch.float32


def test_dm_control_parts_are_removed(cheetah) -> None:
    keys = set(cheetah.observation_spec.keys())
    assert "observation" in keys and not keys & {"position", "velocity"}


def test_dm_control_action_spec_is_bounded_unit_box(cheetah) -> None:
    spec = cheetah.action_spec
    assert isinstance(spec, Bounded) and spec.shape == (6,) and spec.dtype == torch.float32
    assert torch.equal(spec.space.low, -torch.ones(6))
    assert torch.equal(spec.space.high, torch.ones(6))


def test_dm_control_parts_concatenate_in_spec_order() -> None:
    env = make_env("walker-walk")
    (cat,) = [t for t in env.transform if isinstance(t, CatTensors)]
    assert list(cat.in_keys) == ["orientations", "height", "velocity"]
    assert env.observation_spec["observation"].shape == (24,)


def test_rollout_has_counters_and_init_flag(cheetah) -> None:
    td = cheetah.rollout(5)
    assert td["next", "step_count"].squeeze(-1).tolist() == [1, 2, 3, 4, 5]
    assert td["next", "episode_reward"].shape == (5, 1)
    assert td["is_init"].squeeze(-1).tolist() == [True, False, False, False, False]


def test_episode_reward_sums_rewards(cheetah) -> None:
    td = cheetah.rollout(5)
    torch.testing.assert_close(td["next", "episode_reward"][-1], td["next", "reward"].sum(0))


def test_max_episode_steps_truncates() -> None:
    env = make_env("Pendulum-v1", max_episode_steps=3)
    td = env.rollout(10)
    assert td.shape == (3,) and td["next", "truncated"][-1].item()


def test_frame_skip_is_passed_to_the_library_env() -> None:
    assert make_env("cheetah-run", frame_skip=2).base_env.frame_skip == 2


@pytest.mark.parametrize(
    ("name", "obs_dim", "act_dim", "high"),
    [("Pendulum-v1", 3, 1, 2.0), ("HalfCheetah-v5", 17, 6, 1.0)],
)
def test_gym_task(name: str, obs_dim: int, act_dim: int, high: float) -> None:
    env = make_env(name, seed=0)
    td = env.rollout(3)
    assert td["observation"].shape == (3, obs_dim) and td["observation"].dtype == torch.float32
    assert isinstance(env.action_spec, Bounded) and env.action_spec.shape == (act_dim,)
    assert torch.all(env.action_spec.space.high == high)


@pytest.mark.parametrize("name", ["cheetah-run", "Pendulum-v1"])
def test_same_seed_gives_same_first_observation(name: str) -> None:
    first = [make_env(name, seed=3).reset()["observation"] for _ in range(2)]
    torch.testing.assert_close(first[0], first[1])


@pytest.mark.parametrize("name", ["cheetah-run", "Pendulum-v1"])
def test_different_seeds_give_different_first_observations(name: str) -> None:
    first = [make_env(name, seed=seed).reset()["observation"] for seed in (1, 2)]
    assert not torch.equal(first[0], first[1])


def test_discrete_action_task_raises() -> None:
    with pytest.raises(ValueError, match=r"env\.name='CartPole-v1' .*only continuous-action"):
        make_env("CartPole-v1")


def test_unknown_name_raises_before_building() -> None:
    with pytest.raises(ValueError, match=r"env\.name='nope-nope'"):
        make_env("nope-nope")


@pytest.mark.parametrize(
    ("kwargs", "key"),
    [({"frame_skip": 0}, "env.frame_skip"), ({"max_episode_steps": 0}, "env.max_episode_steps")],
)
def test_invalid_counts_raise(kwargs: dict, key: str) -> None:
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        make_env("cheetah-run", **kwargs)
