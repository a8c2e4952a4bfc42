"""The suite's tiny actor / critic networks, action spec and synthetic transition batches.

In a module of their own, not in conftest.py, so that pytest-xdist's controller process, which
imports conftest.py but runs no test, does not import torch and TorchRL before starting the
workers (several seconds, paid once per pytest run before any test starts).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.modules import MLP, Actor, ValueOperator

N_OBS, N_ACT = 3, 2


def make_spec(n_act: int = N_ACT, low: float = -1.0, high: float = 1.0) -> Bounded:
    return Bounded(torch.full((n_act,), low), torch.full((n_act,), high), (n_act,))


def make_actor(spec: Bounded | None = None, n_obs: int = N_OBS, dtype=torch.float32) -> Actor:
    spec = make_spec() if spec is None else spec
    n_act = spec.shape[-1]
    net = MLP(in_features=n_obs, out_features=n_act, num_cells=[16], activate_last_layer=False)
    # tanh keeps the actor's action inside [-1, 1], as the paper's tanh-bounded actor.
    module = torch.nn.Sequential(net, torch.nn.Tanh()).to(dtype)
    return Actor(module, spec=spec)


def make_critic(n_obs: int = N_OBS, n_act: int = N_ACT, dtype=torch.float32) -> ValueOperator:
    net = MLP(in_features=n_obs + n_act, out_features=1, num_cells=[16]).to(dtype)
    return ValueOperator(net, in_keys=["observation", "action"])


def make_batch(
    batch: tuple[int, ...] = (8,), n_obs: int = N_OBS, n_act: int = N_ACT, dtype=torch.float32
) -> TensorDict:
    return TensorDict(
        {
            "observation": torch.randn(*batch, n_obs, dtype=dtype),
            "action": torch.rand(*batch, n_act, dtype=dtype) * 2 - 1,
            ("next", "observation"): torch.randn(*batch, n_obs, dtype=dtype),
            ("next", "reward"): torch.randn(*batch, 1, dtype=dtype),
            ("next", "done"): torch.zeros(*batch, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(*batch, 1, dtype=torch.bool),
        },
        list(batch),
    )


def compile_with_backend(monkeypatch, backend: str) -> None:
    """Make every ``torch.compile`` call of the test use ``backend`` (undone after the test)."""
    real_compile = torch.compile
    monkeypatch.setattr(
        torch, "compile", lambda fn, **kw: real_compile(fn, **{**kw, "backend": backend})
    )
