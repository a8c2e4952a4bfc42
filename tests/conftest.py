"""Shared fixtures (the networks and batches come from tests/builders.py) and the suite's hooks.

Nothing heavy is imported at module level: pytest-xdist's controller process imports this file
but runs no test, and importing torch there would delay the workers' start by several seconds.
"""

from __future__ import annotations

import os

import suite_environment  # noqa: F401  (first: it sets what torch reads when imported)

# isort: split
import pytest


def pytest_configure(config):
    # Under pytest-xdist (`pytest -n 2`, as CI runs the full suite), one intra-op thread per
    # worker: two workers of two threads each on two cores oversubscribe them, and OpenMP's
    # spinning threads then make a compute-bound test 10-20x slower. (The app's subprocess runs
    # are given one thread by their tests already.) The controller runs no test: no torch there.
    if "PYTEST_XDIST_WORKER" in os.environ:
        import torch

        torch.set_num_threads(1)


def pytest_collection_modifyitems(config, items):
    """The slow tests first, each tier in its collected order (a stable sort).

    pytest-xdist hands tests out in this order: a slow test started last would keep one worker
    busy for a minute after the other has finished.
    """
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture(autouse=True)
def _seed():
    import torch

    torch.manual_seed(0)


@pytest.fixture
def spec():
    from builders import make_spec

    return make_spec()


@pytest.fixture
def actor(spec):
    from builders import make_actor

    return make_actor(spec)


@pytest.fixture
def critic():
    from builders import make_critic

    return make_critic()


@pytest.fixture
def batch():
    from builders import make_batch

    return make_batch()
