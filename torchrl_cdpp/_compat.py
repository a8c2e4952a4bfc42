"""The TorchRL and tensordict releases this project supports: the one place for version matters.

TorchRL and tensordict are released in pairs (torchrl 0.14.x with tensordict 0.14.x, 0.15.x with
0.15.x). The project supports the minor releases in :data:`SUPPORTED_RELEASES`, declared in
``pyproject.toml`` as ``>=0.14,<0.16`` for both. CI (``.ci/run``) runs the full test suite on the
newest of them and the fast tier (``pytest -m "not slow"``) on the older one, each in its own
virtual environment.

Every TorchRL and tensordict API the project uses behaves the same in both releases (the whole
suite passes on each), so no shim is needed yet. When a release changes one, the code that tells
the releases apart goes here, and ``tests/test_compat.py`` tests it under each.

Example:
    >>> minor_release("0.15.7")
    '0.15'
    >>> installed_releases()["torchrl"] in SUPPORTED_RELEASES
    True
"""

from __future__ import annotations

from importlib.metadata import version

__all__ = ["SUPPORTED_RELEASES", "installed_releases", "minor_release"]

#: The TorchRL / tensordict minor releases the project is tested on, oldest first.
SUPPORTED_RELEASES: tuple[str, ...] = ("0.14", "0.15")


def minor_release(full_version: str) -> str:
    """``"major.minor"`` of a version string such as ``"0.15.7"`` or ``"0.14.1+cpu"``."""
    parts = full_version.split("+", 1)[0].split(".")
    if len(parts) < 2 or not all(part.isdigit() for part in parts[:2]):
        raise ValueError(f"full_version={full_version!r} is not a 'major.minor[.patch]' version")
    return ".".join(parts[:2])


def installed_releases() -> dict[str, str]:
    """The installed minor release of ``torchrl`` and of ``tensordict``."""
    return {name: minor_release(version(name)) for name in ("torchrl", "tensordict")}
