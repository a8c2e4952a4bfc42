"""NStepReturns: TorchRL's MultiStep, with the termination carried to each window's end."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data.postprocs import MultiStep

from torchrl_cdpp import CDPPLoss, NStepReturns

from builders import make_actor, make_critic

GAMMA = 0.9


def trajectories(ends: dict[int, str], steps: int = 10, rows: int = 1) -> TensorDict:
    """``rows`` copies of a trajectory batch (time last) ending at ``ends``: step -> kind.

    Observations count the steps (``s_t = t``), so a next observation says which step it is.
    """
    done = torch.zeros(steps, 1, dtype=torch.bool)
    terminated = done.clone()
    for step, kind in ends.items():
        done[step] = True
        terminated[step] = kind == "terminated"
    t = torch.arange(steps, dtype=torch.float32).unsqueeze(-1)
    data = TensorDict(
        {
            "observation": t,
            "action": torch.zeros(steps, 1),
            ("next", "observation"): t + 1,
            ("next", "reward"): torch.rand(steps, 1),
            ("next", "done"): done,
            ("next", "terminated"): terminated,
            ("next", "truncated"): done & ~terminated,
        },
        [steps],
    )
    return data.expand(rows, steps).clone() if rows > 1 else data


def test_windows_that_reach_a_termination_are_terminated():
    data = trajectories({4: "terminated", 7: "truncated"})
    ours, torchrl = NStepReturns(GAMMA, 3)(data), MultiStep(GAMMA, 3)(data)
    # MultiStep's terminated stays step t's: steps 2 and 3 would bootstrap from s_5, terminal.
    assert torchrl["next", "terminated"].squeeze(-1).nonzero().flatten().tolist() == [4]
    assert ours["next", "terminated"].squeeze(-1).nonzero().flatten().tolist() == [2, 3, 4]
    assert ours["next", "observation"][2:5].flatten().tolist() == [5.0, 5.0, 5.0]
    # A window that ends at a truncation bootstraps from the truncated state, as before.
    assert ours["next", "observation"][6].item() == 8.0 and not ours["next", "terminated"][6]
    # Everything else is MultiStep's output.
    rest = ours.exclude(("next", "terminated"))
    assert set(rest.keys(True, True)) == set(
        torchrl.exclude(("next", "terminated")).keys(True, True)
    )
    assert (rest == torchrl.exclude(("next", "terminated"))).all()


def test_the_input_batch_is_left_as_it_was():
    data = trajectories({4: "terminated"})
    before = data.clone()
    NStepReturns(GAMMA, 3)(data)
    assert set(data.keys(True, True)) == set(before.keys(True, True))
    assert (data == before).all()


def test_rows_are_separate_environments():
    data = trajectories({4: "terminated"}, rows=2)
    data["next", "terminated"][1] = False  # row 1's episode is only truncated
    data["next", "truncated"][1, 4] = True
    out = NStepReturns(GAMMA, 3)(data)
    assert out.batch_size == data.batch_size
    assert out["next", "terminated"][0].squeeze(-1).nonzero().flatten().tolist() == [2, 3, 4]
    assert not out["next", "terminated"][1].any()


def test_a_window_ending_at_a_termination_does_not_bootstrap_in_cdpp():
    # alpha = 0, zero noise: y = R + gamma^n (1 - terminated) Psi^-(s', mu^-(s')) -> y = R there.
    data = trajectories({4: "terminated"}, steps=6)
    data["observation"] = data["observation"].expand(6, 3).clone()
    data["next", "observation"] = data["next", "observation"].expand(6, 3).clone()
    data["action"] = torch.zeros(6, 2)
    out = NStepReturns(GAMMA, 3)(data)
    loss = CDPPLoss(make_actor(), make_critic(), noise_std=0.0, alpha=0.0, reduction="none")
    loss.make_value_estimator(gamma=GAMMA)
    target = loss.loss_value(out)[1]["target_value"]
    reward = out["next", "reward"].squeeze(-1)
    torch.testing.assert_close(target[2:5], reward[2:5])
    assert (target[:2] - reward[:2]).abs().min() > 1e-4  # those still bootstrap


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"gamma": GAMMA, "n_steps": 0}, "n_steps must be an integer >= 1, got 0"),
        ({"gamma": GAMMA, "n_steps": 2.5}, "n_steps must be an integer >= 1, got 2.5"),
        ({"gamma": 1.5, "n_steps": 3}, "gamma must be"),
    ],
)
def test_bad_arguments_are_refused_by_name(kwargs, message):
    with pytest.raises(ValueError, match=message):
        NStepReturns(**kwargs)


def test_a_batch_without_the_termination_flag_is_refused_by_name():
    data = trajectories({}).exclude(("next", "terminated"))
    with pytest.raises(
        KeyError, match=r"NStepReturns: the batch has no .*terminated.* entry \(terminated_key\)"
    ):
        NStepReturns(GAMMA, 3)(data)
