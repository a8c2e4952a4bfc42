"""A run directory that no two processes share, checkpoints that commit whole, resumes that learn.

Each test is one of the faults a hostile user or an unlucky cluster causes: a second process on
a run's folder, a fresh run pointed at a finished one, a kill at each write boundary of a
checkpoint, a resume with no buffer and few frames left, an edited ``config.yaml``, a logger that
cannot open, a torn metrics row, a full disk, a bad job in a multirun. Where nothing should
change, the run directory is compared byte for byte before and after.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from torchrl_cdpp.app.atomic import CRASH_AT
from torchrl_cdpp.app.checkpoint import load_checkpoint
from torchrl_cdpp.app.cli import INTERRUPTED_STARTING
from torchrl_cdpp.app.lock import LOCK_NAME
from torchrl_cdpp.app.metrics import MetricsError, MetricsWriter
from torchrl_cdpp.app.schedule import Schedule, count_updates, refill_until

from . import forked
from .command_line import EVALUATE, TRAIN, assert_one_error_line, run_command_line
from .test_rundir import SHORT

ROOT = Path(__file__).resolve().parents[2]

# SHORT: Pendulum with 100-step episodes and tiny networks; each run is a few seconds.


def _snapshot(run_dir: Path) -> dict[str, bytes]:
    """Every file of the run by content, but Hydra's own records (``.hydra/``, the job's log)
    and the lock file, which holds the pid of whoever last took the lock."""
    return {
        str(p.relative_to(run_dir)): p.read_bytes()
        for p in sorted(run_dir.rglob("*"))
        if p.is_file() and ".hydra" not in p.parts and p.suffix != ".log" and p.name != LOCK_NAME
    }


def _status(run_dir: Path) -> dict:
    return json.loads((run_dir / "status.json").read_text())


def _train(run_dir: Path, *args: str, monkeypatch):
    return run_command_line(TRAIN, *args, f"hydra.run.dir={run_dir}", monkeypatch=monkeypatch)


def _child_env(**extra: str) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_SILENT": "true", **extra}
    env.pop(CRASH_AT, None)
    env.update(extra)
    return env


def _subprocess(*args: str, timeout: int = 300, **env: str) -> subprocess.CompletedProcess:
    return forked.run(TRAIN, *args, env=_child_env(**env), cwd=ROOT, timeout=timeout)


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A finished 400-frame run with its buffer dumped; each test works on a copy."""
    run_dir = tmp_path_factory.mktemp("safety") / "run"
    proc = _subprocess(
        *SHORT,
        "collector.total_frames=400",
        "checkpoint.save_buffer=true",
        f"hydra.run.dir={run_dir}",
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return run_dir


def _copy(finished: Path, tmp_path: Path) -> Path:
    run_dir = tmp_path / "run"
    shutil.copytree(finished, run_dir)
    return run_dir


def _as_if_trained_with(run_dir: Path, key: str, value) -> None:
    """The run as one started with ``key=value``: its config.yaml and its checkpoint's copy."""
    path = run_dir / "config.yaml"
    cfg = OmegaConf.load(path)
    OmegaConf.update(cfg, key, value)
    path.write_text(OmegaConf.to_yaml(cfg))
    checkpoint = run_dir / "checkpoints" / "last.pt"
    state = load_checkpoint(checkpoint)
    section, name = key.split(".")
    state["config"][section][name] = value
    torch.save(state, checkpoint)


# -- 1. one process per run directory ----------------------------------------------------------


@pytest.fixture
def lock_holder(tmp_path):
    """Another process that holds a run directory's lock (as a run in progress does)."""

    def hold(run_dir: Path) -> forked.Started | subprocess.Popen:
        script = tmp_path / f"hold_{len(started)}.py"
        script.write_text(
            textwrap.dedent(
                f"""
                import time
                from pathlib import Path
                from torchrl_cdpp.app.lock import lock_run_dir
                lock_run_dir(Path({str(run_dir)!r}), "hydra.run.dir")
                time.sleep(120)
                """
            )
        )
        proc = forked.start(script, env=_child_env(), cwd=tmp_path)
        started.append(proc)
        lock, deadline = run_dir / LOCK_NAME, time.monotonic() + 120
        while not (lock.is_file() and lock.read_text() == str(proc.pid)):  # it holds the lock
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() < deadline, f"no lock on {run_dir} after 120 s"
            time.sleep(0.02)
        return proc

    started: list[forked.Started | subprocess.Popen] = []
    yield hold
    for proc in started:
        with proc:  # and waited for, or (forked) its scratch folder removed
            proc.kill()


@pytest.mark.parametrize("how", ["fresh", "resume"])
def test_a_second_process_on_a_run_directory_is_refused_naming_the_holder(
    finished, tmp_path, lock_holder, monkeypatch, how
):
    run_dir = _copy(finished, tmp_path)
    holder = lock_holder(run_dir)
    before = _snapshot(run_dir)
    if how == "fresh":
        proc = _train(run_dir, *SHORT, "collector.total_frames=400", monkeypatch=monkeypatch)
    else:
        proc = _train(
            tmp_path / "u",
            f"resume={run_dir}",
            "collector.total_frames=600",
            monkeypatch=monkeypatch,
        )
    assert_one_error_line(proc, f"is in use by process {holder.pid}")
    assert _snapshot(run_dir) == before


def test_the_lock_goes_with_the_process_that_held_it(finished, tmp_path, lock_holder, monkeypatch):
    run_dir = _copy(finished, tmp_path)
    holder = lock_holder(run_dir)
    holder.send_signal(signal.SIGKILL)  # a holder killed -9 leaves no stale lock
    holder.wait()
    proc = _train(
        tmp_path / "u", f"resume={run_dir}", "collector.total_frames=600", monkeypatch=monkeypatch
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert _status(run_dir)["frames"] == 600


def test_a_fresh_run_into_a_finished_one_is_refused_with_the_resume_command(
    finished, tmp_path, monkeypatch
):
    run_dir = _copy(finished, tmp_path)
    before = _snapshot(run_dir)
    proc = _train(run_dir, *SHORT, "collector.total_frames=400", "seed=1", monkeypatch=monkeypatch)
    assert_one_error_line(
        proc, "already holds a run (config.yaml, metrics.csv, checkpoints/last.pt"
    )
    assert f"resume={run_dir}" in proc.stderr
    assert _snapshot(run_dir) == before


def test_a_run_without_a_checkpoint_is_not_taken_for_a_resumable_one(tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "metrics.csv").write_text("step,key,value\n100,train/return,-1.0\n")
    proc = _train(run_dir, *SHORT, "collector.total_frames=400", monkeypatch=monkeypatch)
    assert_one_error_line(proc, "it has no checkpoint to resume from: delete it")


# -- 2. a checkpoint commits whole; a resume learns as the uninterrupted run does -------------

#: The write boundaries of a checkpoint with its buffer dump, in the order a save passes them.
BOUNDARIES = (
    "before-rename:tensors.pt",
    "before-rename:buffer.json",
    "dump-complete",
    "before-rename:last.pt",
    "after-rename:last.pt",
    "checkpoint-committed",
)

KILLED = [*SHORT, "collector.total_frames=600", "checkpoint.save_buffer=true"]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> dict:
    run_dir = tmp_path_factory.mktemp("uninterrupted") / "run"
    proc = _subprocess(*KILLED, f"hydra.run.dir={run_dir}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return _status(run_dir)


@pytest.mark.slow
@pytest.mark.parametrize("boundary", BOUNDARIES)
def test_a_kill_at_any_write_boundary_leaves_a_run_that_resumes_whole(
    tmp_path, uninterrupted, boundary
):
    run_dir = tmp_path / "run"
    # The second checkpoint (frame 400): one generation is already there to be replaced.
    killed = _subprocess(*KILLED, f"hydra.run.dir={run_dir}", **{CRASH_AT: f"{boundary}:2"})
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    resumed = _subprocess(f"resume={run_dir}", "collector.total_frames=600")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "refilling" not in resumed.stdout  # the buffer came back with its checkpoint
    status = _status(run_dir)
    assert status["status"] == "finished" and status["frames"] == 600
    assert status["updates"] == status["expected_updates"] == uninterrupted["updates"] > 0
    leftovers = [p.name for p in run_dir.rglob("*") if ".tmp-" in p.name]
    assert not leftovers
    assert [p.name for p in (run_dir / "checkpoints" / "buffer").iterdir()] == ["frames-600"]
    rows = (run_dir / "metrics.csv").read_text().splitlines()[1:]
    keys = [tuple(row.split(",")[:2]) for row in rows]
    assert len(keys) == len(set(keys))  # one history: no row logged twice


@pytest.mark.slow
def test_a_kill_during_a_resumes_own_writes_leaves_it_resumable(finished, tmp_path):
    run_dir = _copy(finished, tmp_path)
    killed = _subprocess(
        f"resume={run_dir}",
        "collector.total_frames=600",
        **{CRASH_AT: "before-rename:metrics.csv"},
    )
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    assert _snapshot(run_dir).keys() >= {"metrics.csv", "config.yaml", "checkpoints/last.pt"}
    resumed = _subprocess(f"resume={run_dir}", "collector.total_frames=600")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert _status(run_dir)["updates"] == _status(run_dir)["expected_updates"]


def test_a_buffer_dir_holding_another_runs_dumps_is_refused_for_a_fresh_run(
    finished, tmp_path, monkeypatch
):
    first = _copy(finished, tmp_path)
    shared = first / "checkpoints" / "buffer"  # the finished run's dumps
    before = _snapshot(first)
    proc = _train(
        tmp_path / "other",
        *SHORT,
        "collector.total_frames=400",
        "checkpoint.save_buffer=true",
        f"checkpoint.buffer_dir={shared}",
        monkeypatch=monkeypatch,
    )
    assert_one_error_line(proc, "it holds another run's buffer dumps (frames-400)")
    assert _snapshot(first) == before
    assert not (tmp_path / "other" / "config.yaml").exists()


def test_a_buffer_dir_in_use_by_another_run_is_refused_naming_it(
    tmp_path, lock_holder, monkeypatch
):
    shared = tmp_path / "buffers"
    shared.mkdir()
    holder = lock_holder(shared)  # a run in progress that dumps there
    proc = _train(
        tmp_path / "run",
        *SHORT,
        "collector.total_frames=400",
        "checkpoint.save_buffer=true",
        f"checkpoint.buffer_dir={shared}",
        monkeypatch=monkeypatch,
    )
    assert_one_error_line(proc, f"is in use by process {holder.pid}")
    assert "checkpoint.buffer_dir=" in proc.stderr
    assert not (tmp_path / "run" / "config.yaml").exists()


def test_leftovers_of_a_killed_process_are_removed_on_the_next_start(
    finished, tmp_path, monkeypatch
):
    run_dir = _copy(finished, tmp_path)
    (run_dir / "checkpoints" / ".last.pt.tmp-99999").write_bytes(b"x" * 1000)
    (run_dir / "checkpoints" / "buffer" / "frames-500.tmp-99999").mkdir()
    proc = _train(
        tmp_path / "u", f"resume={run_dir}", "collector.total_frames=600", monkeypatch=monkeypatch
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert not [p for p in run_dir.rglob("*") if ".tmp-" in p.name]
    assert [p.name for p in (run_dir / "checkpoints" / "buffer").iterdir()] == ["frames-600"]


def test_a_resume_without_the_buffer_refills_no_further_than_leaves_a_batch_to_learn(
    finished, tmp_path, monkeypatch
):
    # A run with 400 random frames first, stopped at 400: the refill would take 400 frames,
    # past the end at 700 (no update, "finished"); it shrinks to 200, and the last batch learns.
    run_dir = _copy(finished, tmp_path)
    _as_if_trained_with(run_dir, "collector.init_random_frames", 400)
    before = _status(run_dir)["updates"]
    proc = _train(
        tmp_path / "u",
        f"resume={run_dir}",
        "collector.total_frames=700",
        "checkpoint.save_buffer=false",
        monkeypatch=monkeypatch,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    status = _status(run_dir)
    assert status["updates"] == before + 100  # one batch of 100 frames learned, utd 1
    assert "until frame 600 before updates resume" in proc.stdout
    schedule = Schedule(100, 64, 1.0, 10**6)
    assert refill_until(schedule, frames=400, total=700, init_random_frames=400) == 600


def test_the_pending_updates_of_a_stop_run_after_the_refill(finished, tmp_path, monkeypatch):
    run_dir = _copy(finished, tmp_path)
    path = run_dir / "checkpoints" / "last.pt"
    state = load_checkpoint(path)
    state["pending_updates"] = 37.0  # a stop between the updates of a batch
    torch.save(state, path)
    before = _status(run_dir)["updates"]
    proc = _train(
        tmp_path / "u",
        f"resume={run_dir}",
        "collector.total_frames=700",
        "checkpoint.save_buffer=false",
        monkeypatch=monkeypatch,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    # The refill (100 frames, as the run had) leaves the batches at 600 and 700 to learn.
    assert _status(run_dir)["updates"] == before + 37 + 200


@pytest.mark.parametrize(
    ("total", "named"),
    [
        (
            400,
            "collector.total_frames=400 is invalid when resuming: the checkpoint is at frame 400",
        ),
        (
            300,
            "collector.total_frames=300 is invalid when resuming: the checkpoint is at frame 400",
        ),
    ],
)
def test_a_resume_with_nothing_left_to_learn_is_refused_by_name(
    finished, tmp_path, monkeypatch, total, named
):
    run_dir = _copy(finished, tmp_path)
    before = _snapshot(run_dir)
    proc = _train(
        tmp_path / "u",
        f"resume={run_dir}",
        f"collector.total_frames={total}",
        monkeypatch=monkeypatch,
    )
    assert_one_error_line(proc, named)
    assert _snapshot(run_dir) == before


def test_a_resume_whose_batches_never_fill_a_batch_is_refused_by_name(
    finished, tmp_path, monkeypatch
):
    run_dir = _copy(finished, tmp_path)
    _as_if_trained_with(run_dir, "optim.batch_size", 256)
    before = _snapshot(run_dir)
    # No buffer, 100 frames left, a batch of 256: as a fresh run would be, refused up front.
    proc = _train(
        tmp_path / "u",
        f"resume={run_dir}",
        "collector.total_frames=500",
        "checkpoint.save_buffer=false",
        monkeypatch=monkeypatch,
    )
    assert_one_error_line(proc, "the rest of the run (frames 400 to 500) makes no gradient update")
    assert _snapshot(run_dir) == before


def test_count_updates_is_the_loops_count():
    # A fresh 1000-frame run: learning after frame 300, one update per frame (the test_behaviour
    # runs), and a resume from 600 with the buffer's 600 transitions back.
    schedule = Schedule(100, 64, 1.0, 5000)
    assert count_updates(schedule, start=0, end=1000, learning_starts=300) == 700
    resumed = count_updates(schedule, start=600, end=1000, learning_starts=300, buffered=600)
    assert resumed == 400
    # utd 0.1 over ten learned batches: the loop's float sum gives 0.999..., no update.
    tenth = Schedule(1, 1, 0.1, 5000)
    assert count_updates(tenth, start=0, end=11, learning_starts=1) == 0
    assert count_updates(tenth, start=0, end=12, learning_starts=1) == 1


# -- 3. the saved config is the checkpoint's config -------------------------------------------

EDITS = {
    "seed": 7,
    "network.activation": "tanh",
    "env.frame_skip": 2,
    "env.reward_scale": 0.5,
    "algo.tau": 0.01,
    "algo.operator": "boltzmann",
}


@pytest.mark.parametrize("key", list(EDITS))
def test_an_edited_config_yaml_is_refused_by_name_on_resume_and_evaluation(
    finished, tmp_path, monkeypatch, key
):
    run_dir = _copy(finished, tmp_path)
    path = run_dir / "config.yaml"
    cfg = OmegaConf.load(path)
    OmegaConf.update(cfg, key, EDITS[key])
    path.write_text(OmegaConf.to_yaml(cfg))
    before = _snapshot(run_dir)
    proc = _train(
        tmp_path / "u", f"resume={run_dir}", "collector.total_frames=600", monkeypatch=monkeypatch
    )
    assert_one_error_line(proc, f"but config.yaml has {key}={EDITS[key]!r}")
    evaluated = run_command_line(
        EVALUATE, f"checkpoint={run_dir / 'checkpoints' / 'last.pt'}", monkeypatch=monkeypatch
    )
    assert_one_error_line(evaluated, f"config.yaml has {key}={EDITS[key]!r}")
    assert _snapshot(run_dir) == before


def test_the_keys_a_resume_may_change_change(finished, tmp_path, monkeypatch):
    run_dir = _copy(finished, tmp_path)
    proc = _train(
        tmp_path / "u",
        f"resume={run_dir}",
        "collector.total_frames=600",
        "logger=tensorboard",
        "logger.eval_iter=100",
        "checkpoint.interval=100",
        monkeypatch=monkeypatch,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    saved = OmegaConf.load(run_dir / "config.yaml")
    assert (saved.logger.backend, saved.logger.eval_iter) == ("tensorboard", 100)


def test_another_algorithm_on_a_resume_is_refused_naming_both(finished, tmp_path, monkeypatch):
    run_dir = _copy(finished, tmp_path)
    before = _snapshot(run_dir)
    proc = _train(
        tmp_path / "u",
        f"resume={run_dir}",
        "collector.total_frames=600",
        "algo=td3",
        monkeypatch=monkeypatch,
    )
    assert_one_error_line(
        proc, "algo='td3' is invalid when resuming: the run has algo='cdpp'; only"
    )
    assert _snapshot(run_dir) == before


def test_a_text_file_as_config_yaml_is_called_not_a_runs_config(finished, tmp_path, monkeypatch):
    run_dir = _copy(finished, tmp_path)
    (run_dir / "config.yaml").write_text("notes of the experiment, not a config\n")
    before = _snapshot(run_dir)
    for script, args in (
        (TRAIN, [f"resume={run_dir}", "collector.total_frames=600", f"hydra.run.dir={tmp_path}/u"]),
        (EVALUATE, [f"checkpoint={run_dir}/checkpoints/last.pt", f"hydra.run.dir={tmp_path}/e"]),
    ):
        proc = run_command_line(script, *args, monkeypatch=monkeypatch)
        assert_one_error_line(proc, "config.yaml' is invalid: it is not a run's config")
    assert _snapshot(run_dir) == before


# -- 4. a failed resume changes nothing -------------------------------------------------------


@pytest.mark.parametrize("backend", ["tensorboard", "wandb"])
def test_a_logger_that_cannot_open_is_refused_before_any_write(
    finished, tmp_path, monkeypatch, backend
):
    run_dir = _copy(finished, tmp_path)
    (run_dir / backend).write_text("a file where the logger's folder goes")
    before = _snapshot(run_dir)
    monkeypatch.setenv("WANDB_MODE", "offline")
    proc = _train(
        tmp_path / "u",
        f"resume={run_dir}",
        "collector.total_frames=600",
        f"logger={backend}",
        monkeypatch=monkeypatch,
    )
    assert_one_error_line(proc, f"logger.backend={backend} is invalid")
    assert _snapshot(run_dir) == before


# -- 6. a multirun goes on past a bad job -----------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("launcher", ["basic", "local"])  # in this process; joblib's processes
def test_a_multirun_runs_every_job_and_names_the_failed_ones(tmp_path, launcher):
    proc = _subprocess(
        "-m",
        *SHORT,
        "collector.total_frames=200",
        "algo.eta=-1,-2,0.05",
        f"hydra/launcher={launcher}",
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
    )
    assert proc.returncode == 2, proc.stderr[-3000:]
    summary = [line for line in proc.stderr.splitlines() if line.startswith("error: multirun")]
    assert len(summary) == 1 and "2 job(s) failed" in summary[0], proc.stderr[-3000:]
    assert "#0 (" in summary[0] and "#1 (" in summary[0] and "#2 (" not in summary[0]
    good = next((tmp_path / "sweep").glob("2_*"))
    assert json.loads((good / "status.json").read_text())["status"] == "finished"


# -- 7. appending to metrics.csv never leaves a torn row ----------------------------------------


def test_a_torn_last_row_is_cut_on_resume(finished, tmp_path, monkeypatch):
    run_dir = _copy(finished, tmp_path)
    with open(run_dir / "metrics.csv", "ab") as f:
        f.write(b"500,train/ret")  # a kill in the middle of a row
    proc = _train(
        tmp_path / "u", f"resume={run_dir}", "collector.total_frames=600", monkeypatch=monkeypatch
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = (run_dir / "metrics.csv").read_text().splitlines()
    assert all(len(line.split(",")) == 3 for line in lines)
    assert "500,train/ret" not in lines


def test_a_write_that_fails_part_way_leaves_the_rows_before_it(tmp_path):
    path = tmp_path / "metrics.csv"
    with MetricsWriter(path) as writer:
        writer.log({"eval/return": 1.5}, step=100)
    size = path.stat().st_size
    script = textwrap.dedent(
        f"""
        import resource, signal
        from torchrl_cdpp.app.metrics import MetricsError, MetricsWriter
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # past the limit a write fails (EFBIG)
        resource.setrlimit(resource.RLIMIT_FSIZE, ({size + 20}, {size + 20}))
        writer = MetricsWriter({str(path)!r})
        try:
            writer.log({{"train/" + "x" * 40: 2.5, "train/y": 3.5}}, step=200)
        except MetricsError as err:
            print(err)
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, env=_child_env()
    )
    assert "could not be appended to" in proc.stdout, proc.stderr[-3000:]
    assert "\n" not in proc.stdout.strip()
    assert path.read_text().splitlines() == ["step,key,value", "100,eval/return,1.5"]
    assert path.stat().st_size == size


def test_a_failed_job_survives_the_trip_back_from_a_launchers_process():
    import pickle

    from torchrl_cdpp.app.cli import JobFailed

    back = pickle.loads(pickle.dumps(JobFailed("#0 (seed=1): bad", 3)))
    assert (str(back), back.code) == ("#0 (seed=1): bad", 3)


def test_a_full_disk_while_logging_is_named():
    with pytest.raises(
        MetricsError, match=r"'/dev/full' could not be appended to: the disk is full"
    ):
        MetricsWriter("/dev/full")  # every write there fails with ENOSPC


# -- 5, 7 and 9: tasks that misbehave, and what the run says of them ---------------------------

HOSTILE = [
    "collector.init_random_frames=100",
    "collector.frames_per_batch=100",
    "collector.total_frames=300",
    "logger.eval_iter=300",
    "logger.eval_episodes=1",
    "network.hidden_sizes=[16]",
    "algo=ddpg",
]


@pytest.fixture
def hostile(monkeypatch):
    from .hostile_envs import register_hostile_envs

    register_hostile_envs()


def test_an_evaluation_episode_without_a_time_limit_ends_at_its_cap(hostile, tmp_path, monkeypatch):
    from .hostile_envs import NO_TIME_LIMIT

    run_dir = tmp_path / "run"
    proc = _train(
        run_dir,
        f"env.name={NO_TIME_LIMIT}",  # no episode ends, in training or in evaluation
        *HOSTILE,
        "logger.eval_max_steps=50",
        monkeypatch=monkeypatch,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert _status(run_dir)["status"] == "finished"
    rows = [line.split(",") for line in (run_dir / "metrics.csv").read_text().splitlines()]
    # A reward of 1 per step: the evaluation's return is its episode's length, the cap.
    assert [float(value) for _, key, value in rows if key == "eval/return"] == [50.0]


def test_non_finite_observations_are_blamed_on_the_environment(hostile, tmp_path, monkeypatch):
    from .hostile_envs import NAN_OBSERVATIONS

    run_dir = tmp_path / "run"
    proc = _train(run_dir, f"env.name={NAN_OBSERVATIONS}", *HOSTILE, monkeypatch=monkeypatch)
    assert proc.returncode == 3, proc.stderr[-3000:]
    assert "the environment returned a non-finite observation" in proc.stderr
    assert "max_grad_norm" not in proc.stderr
    status = _status(run_dir)
    assert status["status"] == "diverged" and NAN_OBSERVATIONS in status["reason"]


def test_an_environment_whose_reset_raises_is_one_line_naming_its_error(
    hostile, tmp_path, monkeypatch
):
    from .hostile_envs import RESET_RAISES

    run_dir = tmp_path / "run"
    proc = _train(run_dir, f"env.name={RESET_RAISES}", *HOSTILE, monkeypatch=monkeypatch)
    assert_one_error_line(proc, "the environment failed to start (RuntimeError: sensor offline)")
    assert not (run_dir / "config.yaml").exists()


def test_a_task_with_matrix_actions_is_one_line_and_writes_nothing(hostile, tmp_path, monkeypatch):
    from .hostile_envs import MATRIX_ACTIONS

    run_dir = tmp_path / "run"
    proc = _train(run_dir, f"env.name={MATRIX_ACTIONS}", *HOSTILE, monkeypatch=monkeypatch)
    assert_one_error_line(proc, "a vector Box of at least one action")
    assert not any((run_dir / name).exists() for name in ("config.yaml", "metrics.csv"))


def test_a_matrix_or_empty_action_space_is_refused_as_not_a_vector():
    from gymnasium import spaces

    from torchrl_cdpp.app.envs import check_gym_spaces

    observations = spaces.Box(-1, 1, (3,))
    for shape in [(2, 2), (0,)]:
        with pytest.raises(
            ValueError, match=rf"a vector Box of at least one action .* {re.escape(str(shape))}"
        ):
            check_gym_spaces("Mine-v0", observations, spaces.Box(-1, 1, shape))


def test_a_text_file_as_last_pt_is_called_unreadable_not_code(finished, tmp_path, monkeypatch):
    run_dir = _copy(finished, tmp_path)
    (run_dir / "checkpoints" / "last.pt").write_text("class: notes\nconfig: mine\n")
    before = _snapshot(run_dir)
    proc = _train(
        tmp_path / "u", f"resume={run_dir}", "collector.total_frames=600", monkeypatch=monkeypatch
    )
    assert_one_error_line(proc, "is unreadable: it is not a file that torch.save wrote")
    assert "execute code" not in proc.stderr
    assert _snapshot(run_dir) == before


@pytest.mark.slow
def test_sigterm_during_an_evaluation_stops_within_seconds_and_the_resume_owes_it(tmp_path):
    run_dir = tmp_path / "run"
    # 1000 evaluation episodes of 100 steps at frame 200: a minute of evaluation.
    args = [*SHORT, "collector.total_frames=400", "logger.eval_episodes=1000"]
    proc = forked.start(TRAIN, *args, f"hydra.run.dir={run_dir}", env=_child_env(), cwd=ROOT)
    metrics = run_dir / "metrics.csv"
    deadline = time.monotonic() + 600  # start-up on a loaded 2-core machine
    while not (metrics.exists() and "\n100," in metrics.read_text()):  # (newlines read as \n)
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1][-3000:]
        time.sleep(0.2)
    time.sleep(3)  # the batch of frame 200, its updates, then into the evaluation
    proc.send_signal(signal.SIGTERM)
    stopped = time.monotonic()
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err[-3000:]
    assert time.monotonic() - stopped < 15
    assert load_checkpoint(run_dir / "checkpoints" / "last.pt")["eval_pending"] is True
    resumed = _subprocess(
        f"resume={run_dir}", "collector.total_frames=400", "logger.eval_episodes=1"
    )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "frames=200 eval/return=" in resumed.stdout and "(the evaluation owed)" in resumed.stdout
    steps = [
        int(line.split(",")[0])
        for line in metrics.read_text().splitlines()
        if ",eval/return," in line
    ]
    assert steps == [200, 400]


def _workers(pid: int) -> list[int]:
    """The collector worker processes a learner spawned."""
    found = subprocess.run(["pgrep", "-P", str(pid), "-f", "spawn_main"], capture_output=True)
    return [int(p) for p in found.stdout.split()]


MULTI = [
    "env=Pendulum-v1",
    "algo=ddpg",
    "collector.kind=multi_sync",
    "collector.num_workers=2",
    "collector.total_frames=40000",
    "collector.init_random_frames=200",
    "network.hidden_sizes=[16]",
    "logger.eval_iter=1000",
    "logger.eval_episodes=1",
]


@pytest.mark.slow
@pytest.mark.parametrize("when", ["learning", "starting"])
def test_a_collector_worker_killed_ends_the_run_by_name_within_seconds(tmp_path, when):
    run_dir = tmp_path / "run"
    # Its workers as the app starts them: spawned, children of the run's own process.
    args = [*MULTI, f"hydra.run.dir={run_dir}"]
    proc = forked.start(TRAIN, *args, env=_child_env(), cwd=ROOT, spawn_workers=True)
    deadline = time.monotonic() + 240
    while not (
        _workers(proc.pid)
        and (
            when == "starting"
            or (run_dir / "metrics.csv").is_file()
            and ",eval/return," in (run_dir / "metrics.csv").read_text()
        )
    ):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1][-3000:]
        time.sleep(0.05)
    os.kill(_workers(proc.pid)[0], signal.SIGKILL)
    killed = time.monotonic()
    out, err = proc.communicate(timeout=120)
    assert time.monotonic() - killed < 30
    done = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    if when == "learning":
        assert_one_error_line(done, "died with exit code -9")
        assert _status(run_dir)["status"] == "stopped"
        assert (run_dir / "checkpoints" / "last.pt").is_file()
    else:  # killed while it started, or just after: either way one line that says so
        assert done.returncode == 2, err[-3000:]
        errors = [line for line in err.splitlines() if line.startswith("error: ")]
        assert len(errors) == 1 and "Traceback" not in err, err[-3000:]
        assert "failed to start" in errors[0] or "died with exit code" in errors[0]


@pytest.mark.slow
def test_a_multirun_into_one_fixed_folder_keeps_the_first_jobs_run(tmp_path):
    sweep = tmp_path / "sweep"
    proc = _subprocess(
        "-m",
        *SHORT,
        "collector.total_frames=200",
        "seed=0,1",
        f"hydra.sweep.dir={sweep}",
        "hydra.sweep.subdir=fixed",
    )
    assert proc.returncode == 2, proc.stderr[-3000:]
    summary = [line for line in proc.stderr.splitlines() if line.startswith("error: multirun")]
    assert len(summary) == 1 and "1 job(s) failed" in summary[0], proc.stderr[-3000:]
    assert "seed=1" in summary[0] and "already holds a run" in summary[0]
    assert _status(sweep / "fixed")["status"] == "finished"
    assert OmegaConf.load(sweep / "fixed" / "config.yaml").seed == 0


# -- 7. a full disk and a read-only mount, for real: a small tmpfs of the test's own ---------


def _can_mount_a_small_disk() -> bool:
    try:
        probe = subprocess.run(
            ["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt"],
            capture_output=True,
            timeout=30,
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    return probe.returncode == 0


SMALL_DISK = pytest.mark.skipif(
    not _can_mount_a_small_disk(),
    reason="needs `unshare -rm` (user and mount namespaces) to mount a small tmpfs",
)


def _on_small_disk(tmp_path: Path, size: str, script: str) -> subprocess.CompletedProcess:
    """``script`` (bash) with ``$DISK`` a tmpfs of ``size`` mounted for it alone.

    The mount lives in a private mount namespace and goes with it: what the test reads after
    the script, the script copies to ``$OUT``. ``fill`` fills the disk to its last byte.
    """
    disk, out = tmp_path / "disk", tmp_path / "out"
    disk.mkdir()
    out.mkdir()
    prelude = textwrap.dedent(
        f"""
        set -u
        DISK={disk}; OUT={out}; PY={sys.executable}; TRAIN={TRAIN}; EVALUATE={EVALUATE}
        fill() {{ dd if=/dev/zero of=$DISK/filler bs=4k 2>/dev/null; true; }}
        mount -t tmpfs -o size={size} tmpfs $DISK
        """
    )
    return subprocess.run(
        ["unshare", "-rm", "bash", "-c", prelude + textwrap.dedent(script)],
        cwd=ROOT,
        env=_child_env(),
        capture_output=True,
        text=True,
        timeout=600,
    )


def _last_status(proc: subprocess.CompletedProcess) -> int:
    """The exit code the script printed as ``rc=N`` (the script's own is its last command's)."""
    return int(re.findall(r"^rc=(\d+)$", proc.stdout, re.M)[-1])


@pytest.mark.slow
@SMALL_DISK
def test_a_full_disk_when_the_run_writes_its_first_file_is_named(tmp_path):
    # Hydra's records go elsewhere and a lock file of an earlier process holds the page the
    # lock needs: the first file the run writes on the full disk is its config.yaml.
    records = tmp_path / "records"
    records.mkdir()
    proc = _on_small_disk(
        tmp_path,
        "256k",
        f"""
        mkdir $DISK/run && echo 12345 > $DISK/run/{LOCK_NAME} && fill
        $PY $TRAIN {" ".join(SHORT)} collector.total_frames=400 hydra.run.dir=$DISK/run \\
            hydra.output_subdir={records}/.hydra \\
            hydra.job_logging.handlers.file.filename={records}/cdpp.log
        echo rc=$?
        ls -A $DISK/run > $OUT/files
        """,
    )
    done = subprocess.CompletedProcess(proc.args, _last_status(proc), proc.stdout, proc.stderr)
    assert_one_error_line(done, "config.yaml' could not be written: the disk is full")
    assert (tmp_path / "out" / "files").read_text().split() == [LOCK_NAME]  # nothing else


@pytest.mark.slow
@SMALL_DISK
def test_a_full_disk_when_hydra_writes_its_records_is_one_line(tmp_path):
    proc = _on_small_disk(
        tmp_path,
        "256k",
        f"""
        fill
        $PY $TRAIN {" ".join(SHORT)} collector.total_frames=400 hydra.run.dir=$DISK/run
        echo rc=$?
        """,
    )
    done = subprocess.CompletedProcess(proc.args, _last_status(proc), proc.stdout, proc.stderr)
    assert_one_error_line(done, "the run's records could not be written: the disk is full")


@pytest.mark.slow
@SMALL_DISK
def test_a_full_disk_during_a_resumes_cut_changes_nothing(finished, tmp_path):
    source = _copy(finished, tmp_path / "source")
    with open(source / "metrics.csv", "ab") as f:
        f.write(b"500,train/return,-1.0\n")  # a row past the checkpoint: the resume cuts it
    before = _snapshot(source)
    resume = f"$PY $TRAIN resume=$DISK/run collector.total_frames=600 hydra.run.dir={tmp_path}/h"
    proc = _on_small_disk(
        tmp_path,
        "512k",
        f"""
        cp -a {source} $DISK/run && fill
        {resume}; echo rc=$?
        cp -a $DISK/run $OUT/full
        rm $DISK/filler
        {resume}; echo rc=$?
        cp -a $DISK/run $OUT/freed
        """,
    )
    first, second = (int(code) for code in re.findall(r"^rc=(\d+)$", proc.stdout, re.M))
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error: ")]
    assert first == 2 and len(errors) == 1 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert "metrics.csv' could not be written: the disk is full" in errors[0], errors
    assert _snapshot(tmp_path / "out" / "full") == before
    assert second == 0, proc.stderr[-3000:]  # once there is room, the same resume runs
    assert _status(tmp_path / "out" / "freed")["status"] == "finished"
    assert "500,train/return,-1.0" not in (tmp_path / "out" / "freed" / "metrics.csv").read_text()


@pytest.mark.slow
@SMALL_DISK
def test_a_full_disk_at_a_checkpoint_is_named_and_recorded(tmp_path):
    # Two 256-wide layers: the checkpoint (networks, targets, optimisers) is about 2 MB.
    proc = _on_small_disk(
        tmp_path,
        "512k",
        f"""
        $PY $TRAIN {" ".join(SHORT)} collector.total_frames=400 'network.hidden_sizes=[256,256]' \\
            hydra.run.dir=$DISK/run
        echo rc=$?
        cp -a $DISK/run $OUT/run
        """,
    )
    done = subprocess.CompletedProcess(proc.args, _last_status(proc), proc.stdout, proc.stderr)
    assert_one_error_line(done, "checkpoints/last.pt' could not be written: the disk is full")
    status = _status(tmp_path / "out" / "run")
    assert status["status"] == "stopped" and "the disk is full" in status["reason"]
    assert not (tmp_path / "out" / "run" / "checkpoints" / "last.pt").exists()


@pytest.mark.slow
@SMALL_DISK
def test_a_video_on_a_read_only_mount_is_refused_before_the_episodes(finished, tmp_path):
    proc = _on_small_disk(
        tmp_path,
        "1m",
        f"""
        cp -a {finished} $DISK/run && mount -o remount,ro $DISK
        $PY $EVALUATE checkpoint=$DISK/run/checkpoints/last.pt video=true episodes=1
        echo rc=$?
        """,
    )
    done = subprocess.CompletedProcess(proc.args, _last_status(proc), proc.stdout, proc.stderr)
    assert_one_error_line(done, "video_path=")
    assert "the file system is read-only" in done.stderr
    assert "checkpoint at" not in proc.stdout  # refused before any episode


# -- 7. SIGINT while the run starts: one line, whatever it was doing --------------------------


def _text(path: Path) -> str:
    return path.read_text() if path.is_file() else ""


def _loaded(pid: int, library: str) -> bool:
    try:
        return library in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


@pytest.mark.parametrize("script", ["cdpp.py", "evaluate.py"])
def test_an_example_interrupted_while_importing_prints_the_apps_line(script):
    # Its own copy of the line: it prints it before torchrl_cdpp (and torch) could be imported.
    text = (ROOT / "examples" / script).read_text()
    assert f'print("error: {INTERRUPTED_STARTING}", file=sys.stderr)' in text


def _interrupted_at(phase: str, run_dir: Path, args: list[str]) -> subprocess.CompletedProcess:
    """A run started with ``args``, sent SIGINT once it reaches ``phase``; its outcome."""
    if phase == "importing":  # a forked process has imported torch already: a new interpreter
        proc = subprocess.Popen(
            [sys.executable, str(TRAIN), *args],
            cwd=ROOT,
            env=_child_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
    else:
        proc = forked.start(TRAIN, *args, env=_child_env(), cwd=ROOT)
    reached = {
        "importing": lambda: _loaded(proc.pid, "libtorch_cpu"),  # torch loads, more follow
        "building": lambda: (run_dir / LOCK_NAME).exists(),  # checks, then the build
        "training": lambda: "\n100," in _text(run_dir / "metrics.csv"),  # the first batch
    }[phase]
    deadline = time.monotonic() + 300
    while not reached():
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1][-3000:]
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


@pytest.mark.slow
@pytest.mark.parametrize("phase", ["importing", "building", "training"])
def test_sigint_while_starting_is_one_line_and_leaves_a_run_to_start_again(tmp_path, phase):
    # The interrupted run is far longer than the test waits, so a SIGINT sent late (a loaded
    # machine can hold this process back for seconds after the phase began) lands in the
    # training loop, whose own stop is recognisable, and never after the run's end; the test
    # then tries again, a few times at most.
    for attempt in range(3):
        run_dir = tmp_path / f"run{attempt}"
        args = [*SHORT, f"hydra.run.dir={run_dir}"]
        done = _interrupted_at(phase, run_dir, [*args, "collector.total_frames=100000"])
        if phase == "training" or done.returncode != 0:
            break
    if phase == "training":  # the loop's own stop: a checkpoint to resume from
        assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr[-3000:]
        assert _status(run_dir)["status"] == "stopped"
        return
    assert_one_error_line(done, "interrupted (SIGINT)")
    found = [
        name for name in ("config.yaml", "metrics.csv", "status.json") if (run_dir / name).exists()
    ]
    if found:  # interrupted between its first write and its first checkpoint: it says so
        assert "delete it to start again" in done.stderr
        shutil.rmtree(run_dir)
    again = _subprocess(*args, "collector.total_frames=400")
    assert again.returncode == 0, again.stderr[-3000:]
