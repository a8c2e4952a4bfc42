"""The TorchRL and tensordict releases this project supports: the one place for version matters.

TorchRL and tensordict are released in pairs (torchrl 0.14.x with tensordict 0.14.x, 0.15.x with
0.15.x). The project supports the minor releases in :data:`SUPPORTED_RELEASES`, declared in
``pyproject.toml`` as ``>=0.14,<0.16`` for both. CI (``.ci/run``) runs the full test suite on the
newest of them and the fast tier (``pytest -m "not slow"``) on the older one, each in its own
virtual environment.

Every TorchRL and tensordict API the project uses behaves the same in both releases (the whole
suite passes on each), except the one told apart here, and ``tests/test_compat.py`` tests it
under each:

* :data:`ATOMIC_WEIGHT_SYNC`: TorchRL 0.15's ``SharedMemWeightSyncScheme`` takes ``atomic``
  (workers of the multi-process collectors keep a private copy of the weights and take each
  update whole, between two policy calls; without it, 0.15 warns that 0.16 will make it the
  default). TorchRL 0.14's has no such option: its workers always read the learner's weights in
  place. :func:`torchrl_cdpp.app.collectors.weight_sync_schemes` picks the scheme from it.

Example:
    >>> minor_release("0.15.7")
    '0.15'
    >>> installed_releases()["torchrl"] in SUPPORTED_RELEASES
    True
"""

from __future__ import annotations

import inspect
from importlib.metadata import version

from torchrl.weight_update import SharedMemWeightSyncScheme

__all__ = ["ATOMIC_WEIGHT_SYNC", "SUPPORTED_RELEASES", "installed_releases", "minor_release"]

#: The TorchRL / tensordict minor releases the project is tested on, oldest first.
SUPPORTED_RELEASES: tuple[str, ...] = ("0.14", "0.15")

#: Whether TorchRL's shared-memory weight sync takes ``atomic`` (TorchRL 0.15; not 0.14). Read
#: from the signature rather than the version, so a patch release that adds it counts.
ATOMIC_WEIGHT_SYNC: bool = "atomic" in inspect.signature(SharedMemWeightSyncScheme).parameters


def minor_release(full_version: str) -> str:
    """``"major.minor"`` of a version string such as ``"0.15.7"`` or ``"0.14.1+cpu"``."""
    parts = full_version.split("+", 1)[0].split(".")
    if len(parts) < 2 or not all(part.isdigit() for part in parts[:2]):
        raise ValueError(f"full_version={full_version!r} is not a 'major.minor[.patch]' version")
    return ".".join(parts[:2])


def installed_releases() -> dict[str, str]:
    """The installed minor release of ``torchrl`` and of ``tensordict``."""
    return {name: minor_release(version(name)) for name in ("torchrl", "tensordict")}
