"""Checkpoints that survive a kill at any moment and never execute code when loaded.

A checkpoint is a plain dictionary of tensors, numbers, strings, lists and dicts, written to a
temporary file, fsynced and renamed over the previous one (a rename is atomic on POSIX), and
read back with ``torch.load(weights_only=True)``, which refuses pickled objects.
"""

from __future__ import annotations

import os
import pickle
import random
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchrl_cdpp.app.atomic import describe_os_error, replace_file
from torchrl_cdpp.app.settings import one_line

__all__ = [
    "CHECKPOINT_VERSION",
    "CheckpointError",
    "load_checkpoint",
    "load_tensors",
    "rng_state",
    "save_checkpoint",
    "set_rng_state",
]


#: The version of the checkpoints written now (``resume.save``); version 1 is read as written.
CHECKPOINT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt or carries objects that a safe load refuses."""


def save_checkpoint(state: dict[str, Any], path: str | os.PathLike) -> Path:
    """Writes ``state`` to ``path`` atomically: temporary file, fsync, rename, fsync of the folder.

    A crash at any point leaves either the previous file or the new one, never a torn file.

    Raises:
        CheckpointError: the file could not be written (a full disk, a read-only folder, a
            file-size limit); the previous checkpoint is left as it was.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return replace_file(path, lambda f: torch.save(state, f))
    except (OSError, RuntimeError) as err:
        raise CheckpointError(
            f"checkpoint {str(path)!r} could not be written: {describe_os_error(err)}; "
            "the previous checkpoint, if any, is unchanged"
        ) from err


def _torch_or_pickle_format(path: Path) -> bool:
    """Whether ``path`` is in torch.save's zip format or a binary pickle (protocol 2 and up)."""
    with open(path, "rb") as f:
        head = f.read(1)
    return head == b"\x80" or zipfile.is_zipfile(path)


def _unsafe_part(err: BaseException) -> str:
    """What the weights-only unpickler refused (its advice to load unsafely is left out)."""
    for line in str(err).splitlines():
        if "Unsupported" in line:
            return f" ({line.split('error:', 1)[-1].strip()})"
    return ""


def load_tensors(path: Path, what: str, *, mmap: bool = False, remedy: str = "") -> Any:
    """``torch.load(weights_only=True)`` of ``path``, every failure one :class:`CheckpointError`.

    The one safe load of the app's files (checkpoints, buffer dumps): pickled objects are
    refused, never executed. ``what`` names the file in the message (``"checkpoint"``,
    ``"buffer dump"``); ``remedy`` is appended to it (e.g. how to resume without the file).
    """
    suffix = f"; {remedy}" if remedy else ""
    try:
        return torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except pickle.UnpicklingError as err:
        if not _torch_or_pickle_format(path):  # text, garbage: refused, but not as code
            raise CheckpointError(
                f"{what} {str(path)!r} is unreadable: it is not a file that torch.save wrote "
                f"(not written by this app?){suffix}"
            ) from err
        raise CheckpointError(
            f"{what} {str(path)!r} was refused: it holds objects other than tensors and plain "
            f"containers, and loading it could execute code{_unsafe_part(err)}{suffix}"
        ) from err
    # torch.load of a file that is not a checkpoint raises many kinds (IndexError, ...).
    except Exception as err:  # noqa: BLE001
        raise CheckpointError(
            f"{what} {str(path)!r} is unreadable (not written by this app?): {one_line(err, named=True)}{suffix}"
        ) from err


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Loads a checkpoint onto the CPU without executing code (``weights_only=True``).

    Raises:
        CheckpointError: the file is missing, unreadable, or holds pickled objects.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist")
    return load_tensors(path, "checkpoint")


def rng_state() -> dict[str, Any]:
    """The RNG states of torch, NumPy and Python, as weights-only-loadable values."""
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {
            "keys": torch.from_numpy(np_state[1].astype(np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "python": _to_lists(random.getstate()),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    """Restores the states saved by :func:`rng_state`."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(
        (
            "MT19937",
            n["keys"].numpy().astype(np.uint32),
            n["pos"],
            n["has_gauss"],
            n["cached_gaussian"],
        )
    )
    random.setstate(_to_tuples(state["python"]))


def _to_lists(x):
    return [_to_lists(v) for v in x] if isinstance(x, tuple) else x


def _to_tuples(x):
    return tuple(_to_tuples(v) for v in x) if isinstance(x, list) else x
