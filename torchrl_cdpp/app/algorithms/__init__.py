"""The registry of the app's algorithms: ``algo.name`` -> :class:`Algorithm`.

Everything that needs to know the algorithms reads this registry: the config's validation (the
allowed ``algo.name`` values and each one's schema), resuming a run
(:func:`~torchrl_cdpp.app.config.structured_config`), the agent
(:func:`~torchrl_cdpp.app.agents.make_agent`), the suite runner (``benchmarks/run_suite.py``)
and the README's table of algorithms (a test compares them).

Adding an algorithm: a module beside these, with its config dataclass (a subclass of
:class:`AlgoConfig`) and its :class:`Algorithm` subclass, registered below (or from anywhere
with :func:`register`); and a ``conf/algo/<name>.yaml`` whose defaults name its schema. A preset
that only changes hyperparameters (``ddpg_cdpp_hparams``) is a YAML file, not an algorithm.

Example:
    >>> names()
    ('cdpp', 'cdpp_b', 'ddpg', 'td3', 'sac')
    >>> get_algorithm("td3").policy_delay(TD3Config())
    2
    >>> schemas()["cdpp_b"] is CDPPConfig
    True
"""

from __future__ import annotations

from typing import Any

from torchrl_cdpp.app.algorithms.base import AlgoConfig, Algorithm, Cost, ParamGroup, UpdateCheck
from torchrl_cdpp.app.algorithms.cdpp import CDPP, CDPPConfig
from torchrl_cdpp.app.algorithms.ddpg import DDPG, DDPGConfig
from torchrl_cdpp.app.algorithms.sac import SAC, SACConfig
from torchrl_cdpp.app.algorithms.td3 import TD3, TD3Config

__all__ = [
    "ALGORITHMS",
    "CDPP",
    "DDPG",
    "SAC",
    "TD3",
    "AlgoConfig",
    "Algorithm",
    "CDPPConfig",
    "Cost",
    "DDPGConfig",
    "ParamGroup",
    "SACConfig",
    "TD3Config",
    "UpdateCheck",
    "get_algorithm",
    "names",
    "register",
    "resolve_defaults",
    "schemas",
    "store_schemas",
]

#: THE registry: every algorithm of the app by ``algo.name``, in the order they are listed.
ALGORITHMS: dict[str, Algorithm] = {}


def register(algorithm: Algorithm, *, replace: bool = False) -> Algorithm:
    """Adds ``algorithm`` under its name (``replace``: over one of the same name); returns it.

    Call :func:`~torchrl_cdpp.app.hydra_store.register_configs` afterwards (again) for Hydra to
    know its schema.
    """
    if not isinstance(algorithm, Algorithm):
        raise TypeError(f"expected an Algorithm, got {algorithm!r}")
    if algorithm.name in ALGORITHMS and not replace:
        raise ValueError(f"an algorithm named {algorithm.name!r} is registered already")
    if not issubclass(algorithm.config, AlgoConfig):
        raise TypeError(f"{algorithm!r}: its config must subclass AlgoConfig")
    ALGORITHMS[algorithm.name] = algorithm
    return algorithm


def names() -> tuple[str, ...]:
    """The registered ``algo.name`` values."""
    return tuple(ALGORITHMS)


def get_algorithm(name: str) -> Algorithm:
    """The algorithm registered as ``name``; a KeyError that lists the names otherwise."""
    try:
        return ALGORITHMS[name]
    except KeyError:
        raise KeyError(f"no algorithm named {name!r}: one of {', '.join(names())}") from None


def schemas() -> dict[str, type[AlgoConfig]]:
    """Each algorithm's config schema, by ``algo.name``."""
    return {name: algorithm.config for name, algorithm in ALGORITHMS.items()}


def resolve_defaults(cfg: Any) -> None:
    """Lets ``cfg.algo``'s algorithm fill its config-dependent defaults, in place.

    A no-op for an unknown name (the validation reports it) and for a resolved config.
    """
    name = getattr(cfg.algo, "name", None)
    if isinstance(name, str) and name in ALGORITHMS:
        ALGORITHMS[name].resolve_defaults(cfg)


def store_schemas(store) -> None:
    """Stores each algorithm's schema in Hydra's ConfigStore ``store``, group ``algo``."""
    for algorithm in ALGORITHMS.values():
        store.store(group="algo", name=algorithm.schema_name, node=algorithm.config)


for _algorithm in (CDPP("cdpp"), CDPP("cdpp_b"), DDPG(), TD3(), SAC()):
    register(_algorithm)
del _algorithm
