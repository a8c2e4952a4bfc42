"""Hydra's ConfigStore: the schemas the YAML files of ``conf/`` build on.

:func:`register_configs` stores them (the only place the app imports Hydra's ConfigStore);
:func:`config_dir` is the ``conf/`` folder the entry points compose from.
"""

from __future__ import annotations

from pathlib import Path

from torchrl_cdpp.app.algorithms import store_schemas
from torchrl_cdpp.app.config import Config, EnvConfig, EvaluateConfig, LoggerConfig

__all__ = ["config_dir", "register_configs"]


def config_dir() -> Path:
    """The ``conf/`` folder of a source checkout (for ``initialize_config_dir``).

    Example:
        >>> (config_dir() / "config.yaml").is_file()
        True
    """
    return Path(__file__).resolve().parents[2] / "conf"


def register_configs() -> None:
    """Store the schemas in Hydra's ConfigStore; call before ``hydra.main`` or ``compose``.

    ``base_config`` is the primary schema (named first in ``conf/config.yaml``), and each
    group has a ``*_schema`` entry that its YAML options list in their own defaults (for
    ``algo``, each registered algorithm's :attr:`~torchrl_cdpp.app.algorithms.Algorithm.schema_name`).
    Calling it again is harmless, and needed after registering another algorithm.

    Example:
        >>> register_configs()
    """
    from hydra.core.config_store import ConfigStore  # lazy: Hydra only for the entry points

    store = ConfigStore.instance()
    store.store(name="base_config", node=Config)
    store.store(group="env", name="env_schema", node=EnvConfig)
    store_schemas(store)  # each registered algorithm's, group algo
    store.store(group="logger", name="logger_schema", node=LoggerConfig)
    store.store(name="evaluate_config", node=EvaluateConfig)
