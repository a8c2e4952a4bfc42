"""The run's metrics: ``metrics.csv`` in long format, and an optional TorchRL logger beside it.

``metrics.csv`` (header ``step,key,value``, one row per scalar) is the run's own record, always
written: plots, the analysis and ``resume`` read it. ``logger.backend`` adds a sink through
TorchRL's loggers: ``wandb`` or ``tensorboard`` (``csv`` adds nothing, ``none`` neither).
"""

from __future__ import annotations

import csv
import io
import math
import os
import warnings
from collections.abc import Mapping
from pathlib import Path

from torchrl_cdpp.app.atomic import write_text

__all__ = ["MetricsWriter", "make_torchrl_logger"]

HEADER = ("step", "key", "value")


class MetricsWriter:
    """Appends ``step,key,value`` rows to ``metrics.csv`` and forwards them to a TorchRL logger.

    Args:
        path: the CSV file; created with its header if absent, appended to otherwise.
        logger: an optional :class:`torchrl.record.loggers.Logger` (W&B, TensorBoard).

    Example:
        >>> import tempfile, pathlib
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "metrics.csv"
        >>> with MetricsWriter(path) as writer:
        ...     writer.log({"eval/return": 12.5}, step=5000)
        >>> path.read_text().splitlines()
        ['step,key,value', '5000,eval/return,12.5']
    """

    def __init__(self, path: str | os.PathLike, logger=None) -> None:
        self.path = Path(path)
        self.logger = logger
        new = not self.path.exists() or self.path.stat().st_size == 0
        self._file = open(self.path, "a", newline="")  # noqa: SIM115 - closed in close()
        self._csv = csv.writer(self._file)
        if new:
            self._csv.writerow(HEADER)
            self._file.flush()

    def log(self, scalars: Mapping[str, float], step: int) -> None:
        """Writes one row per scalar (converted to float) and flushes the file."""
        for key, value in scalars.items():
            value = float(value)
            self._csv.writerow((int(step), key, repr(value) if math.isfinite(value) else value))
            if self.logger is not None:
                self.logger.log_scalar(key, value, step=int(step))
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()

    def __enter__(self) -> MetricsWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @staticmethod
    def truncate(path: str | os.PathLike, max_step: int) -> int:
        """Drops the rows logged after ``max_step`` (when a run resumes from a checkpoint).

        Rewrites the file atomically; returns the number of rows dropped.
        """
        path = Path(path)
        if not path.exists():
            return 0
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
        body = [row for row in rows[1:] if row and int(row[0]) <= max_step]
        dropped = len(rows) - 1 - len(body)
        text = io.StringIO(newline="")
        writer = csv.writer(text)
        writer.writerow(HEADER)
        writer.writerows(body)
        write_text(path, text.getvalue())
        return dropped


def make_torchrl_logger(cfg, run_dir: Path, config: dict, run_id: str | None = None):
    """The TorchRL logger for ``cfg.logger.backend`` (``None`` for ``csv`` and ``none``).

    W&B runs online when credentials exist and ``logger.mode=online``. Without credentials, or
    when W&B cannot be reached within ``WANDB_INIT_TIMEOUT`` seconds (30 by default), the run
    goes on offline (synchronisable later with ``wandb sync``) after a warning: a run never waits
    for a login or a network. ``run_id`` continues an earlier W&B run (on resume).
    """
    backend = cfg.logger.backend
    exp_name = cfg.logger.exp_name or run_dir.name
    if backend in ("csv", "none"):
        return None
    if backend == "tensorboard":
        from torchrl.record.loggers import TensorboardLogger

        return TensorboardLogger(exp_name=exp_name, log_dir=str(run_dir / "tensorboard"))
    if backend != "wandb":
        raise ValueError(
            f"logger.backend={backend!r} is invalid: must be one of csv, wandb, tensorboard, none"
        )
    import wandb
    from torchrl.record.loggers import WandbLogger

    offline = cfg.logger.mode == "offline"
    if not offline and not _wandb_has_credentials():
        warnings.warn(
            "logger.backend=wandb: no W&B credentials found (WANDB_API_KEY or `wandb login`); "
            "logging offline to the run directory instead (sync later with `wandb sync`).",
            stacklevel=2,
        )
        offline = True

    def logger(mode: str):
        # A fresh Settings each time: it captures the mode when it is created.
        settings = wandb.Settings(
            mode=mode, init_timeout=float(os.environ.get("WANDB_INIT_TIMEOUT", 30))
        )
        return WandbLogger(
            exp_name=exp_name,
            offline=mode == "offline",
            save_dir=str(run_dir),
            project=cfg.logger.project,
            group=cfg.logger.group,
            config=config,
            id=run_id,
            settings=settings,
        )

    if offline:
        return logger("offline")
    try:
        return logger("online")
    except Exception as err:  # noqa: BLE001 - W&B raises many kinds; any of them means offline
        warnings.warn(
            f"logger.backend=wandb: W&B is unreachable ({type(err).__name__}: {err}); "
            "logging offline to the run directory instead.",
            stacklevel=2,
        )
        return logger("offline")


def _wandb_has_credentials() -> bool:
    if os.environ.get("WANDB_API_KEY"):
        return True
    netrc = Path(os.environ.get("NETRC", Path.home() / ".netrc"))
    return netrc.exists() and "api.wandb.ai" in netrc.read_text(errors="ignore")
