"""A run directory is data, never code: the buffer dump's format and the checks of a resume.

Fast tier: the dump against TorchRL's own ``loads``, planted pickles, and the checkpoint checks
on an agent built without an environment. Slow tier: real runs of ``examples/cdpp.py`` whose
run directory is damaged case by case, then resumed (or evaluated); each refusal is one named
line, exit 2, and leaves the run directory byte-identical.
"""

from __future__ import annotations

import json
import os
import pickle
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer

from torchrl_cdpp.app.agents import make_agent
from torchrl_cdpp.app.algorithms import CDPPConfig, TD3Config, get_algorithm
from torchrl_cdpp.app.bufferdump import (
    check_dump,
    check_writable,
    dump_folder,
    load_buffer,
    prune_dumps,
    save_buffer,
)
from torchrl_cdpp.app.checkpoint import (
    CHECKPOINT_VERSION,
    CheckpointError,
    load_checkpoint,
    rng_state,
    save_checkpoint,
)
from torchrl_cdpp.app.config import Config
from torchrl_cdpp.app.rundir import (
    agent_layout,
    check_agent_state,
    check_checkpoint,
    check_counters,
    check_metrics,
    check_run_path,
    load_run_config,
)

from . import forked
from .command_line import assert_one_error_line, run_command_line

ROOT = Path(__file__).resolve().parents[2]
TRAIN = ROOT / "examples" / "cdpp.py"
EVALUATE = ROOT / "examples" / "evaluate.py"


class Payload:
    """Unpickling it creates ``marker``: proof that a load executed code."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.mkdir, (str(self.marker),))


# ---------------------------------------------------------------- the buffer dump (fast tier)


def _buffer(size: int = 50) -> TensorDictReplayBuffer:
    return TensorDictReplayBuffer(storage=LazyTensorStorage(size), batch_size=8)


def _filled(rows: int) -> TensorDictReplayBuffer:
    buffer = _buffer()
    data = TensorDict(
        {"observation": torch.randn(rows, 3), ("next", "reward"): torch.randn(rows, 1)}, [rows]
    )
    buffer.extend(data)
    return buffer


#: What _filled stores per row (TensorDictReplayBuffer adds the index).
LAYOUT = {
    ("observation",): (torch.float32, (3,)),
    ("next", "reward"): (torch.float32, (1,)),
    ("index",): (torch.int64, ()),
}


@pytest.mark.parametrize("rows", [30, 70])  # part-filled; wrapped around (cursor 20)
def test_the_dump_restores_the_buffer_that_torchrl_loads_restored(tmp_path, rows):
    buffer = _filled(rows)
    buffer.dumps(tmp_path / "torchrl")
    theirs = _buffer()
    theirs.loads(tmp_path / "torchrl")
    folder = save_buffer(buffer, tmp_path / "ours", frames=rows)
    assert folder == dump_folder(tmp_path / "ours", rows)
    assert check_dump(tmp_path / "ours", rows) is None
    assert not list((tmp_path / "ours").rglob("*.pkl"))
    ours = _buffer()
    load_buffer(ours, folder, LAYOUT)
    assert len(ours) == len(theirs) == min(rows, 50)
    assert ours.writer.state_dict() == theirs.writer.state_dict()
    n = len(ours)
    for key in theirs.storage._storage.keys(True, True):
        assert torch.equal(ours.storage._storage[key][:n], theirs.storage._storage[key][:n]), key
    torch.manual_seed(1)
    a = theirs.sample()
    torch.manual_seed(1)
    b = ours.sample()
    assert (a == b.select(*a.keys(True, True))).all()


def test_a_dump_in_torchrls_pickling_format_is_refused_unread(tmp_path):
    _filled(30).dumps(tmp_path / "buffer")
    marker = tmp_path / "executed"
    with open(tmp_path / "buffer" / "prefetch.pkl", "wb") as f:
        pickle.dump(Payload(marker), f)
    with pytest.raises(CheckpointError, match=r"prefetch\.pkl.*checkpoint\.save_buffer=false"):
        check_dump(tmp_path / "buffer", 30)
    assert not marker.exists()


def test_a_pickle_planted_as_the_dumps_tensors_does_not_execute(tmp_path):
    folder = save_buffer(_filled(30), tmp_path / "buffer", frames=30)
    marker = tmp_path / "executed"
    torch.save({"0": Payload(marker)}, folder / "tensors.pt")
    assert check_dump(tmp_path / "buffer", 30) is None  # the JSON is fine: the load refuses
    with pytest.raises(CheckpointError, match=r"tensors\.pt.*refused"):
        load_buffer(_buffer(), folder, LAYOUT)
    assert not marker.exists()


def _tensor_of(directory: Path, key: list[str]) -> str:
    meta = json.loads((directory / "buffer.json").read_text())
    return str(meta["keys"].index(key))


def _rewrite_tensor(directory: Path, key: list[str], edit) -> None:
    path = directory / "tensors.pt"
    tensors = torch.load(path, weights_only=True)
    name = _tensor_of(directory, key)
    tensors[name] = edit(tensors[name])
    torch.save(tensors, path)


def _rename_key(directory: Path, old: list[str], new: list[str]) -> None:
    path = directory / "buffer.json"
    meta = json.loads(path.read_text())
    meta["keys"][meta["keys"].index(old)] = new
    path.write_text(json.dumps(meta))


def _wider(t: torch.Tensor) -> torch.Tensor:
    return torch.zeros(t.shape[0], 5, dtype=t.dtype)


def _nan_in_row_0(t: torch.Tensor) -> torch.Tensor:
    t = t.clone()
    t[0] = float("nan")
    return t


DAMAGED_DUMPS = {
    "a wider observation": (
        lambda d: _rewrite_tensor(d, ["observation"], _wider),
        r"entry observation is torch.float32 of shape \(5,\) per row, the run stores .*\(3,\)",
    ),
    "an int observation": (
        lambda d: _rewrite_tensor(d, ["observation"], lambda t: t.long()),
        "entry observation is torch.int64",
    ),
    "a renamed key": (
        lambda d: _rename_key(d, ["observation"], ["obs"]),
        r"missing \['observation'\], not stored by this run \['obs'\]",
    ),
    "NaN rewards": (
        lambda d: _rewrite_tensor(d, ["next", "reward"], _nan_in_row_0),
        "entry next/reward holds NaN or infinite values",
    ),
}


@pytest.mark.parametrize("case", list(DAMAGED_DUMPS))
def test_a_dump_unlike_the_runs_buffer_is_refused_by_entry(tmp_path, case):
    damage, message = DAMAGED_DUMPS[case]
    folder = save_buffer(_filled(30), tmp_path / "buffer", frames=30)
    damage(folder)
    with pytest.raises(CheckpointError, match=message) as err:
        load_buffer(_buffer(), folder, LAYOUT)
    assert "tensors.pt" in str(err.value) and "\n" not in str(err.value)


def test_the_dump_holds_the_filled_rows_only(tmp_path):
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1_000_000), batch_size=8)
    buffer.extend(
        TensorDict(
            {"observation": torch.randn(30, 3), ("next", "reward"): torch.randn(30, 1)}, [30]
        )
    )
    folder = save_buffer(buffer, tmp_path / "buffer", frames=30)
    tensors = torch.load(folder / "tensors.pt", weights_only=True)
    assert {t.shape[0] for t in tensors.values()} == {30}
    assert (folder / "tensors.pt").stat().st_size < 50_000  # not 1e6 rows
    restored = TensorDictReplayBuffer(storage=LazyTensorStorage(1_000_000), batch_size=8)
    load_buffer(restored, folder, LAYOUT)
    assert len(restored) == 30 and restored.storage._storage.batch_size == (1_000_000,)
    for key in buffer.storage._storage.keys(True, True):
        assert torch.equal(restored.storage._storage[key][:30], buffer.storage._storage[key][:30])
    torch.manual_seed(1)
    a = buffer.sample()
    torch.manual_seed(1)
    assert (a == restored.sample().select(*a.keys(True, True))).all()


def test_a_dump_whose_rows_are_not_its_len_is_refused(tmp_path):
    folder = save_buffer(_filled(30), tmp_path / "buffer", frames=30)
    _rewrite_tensor(folder, ["observation"], lambda t: t[:20])
    with pytest.raises(CheckpointError, match=r"tensor \d+ must be a tensor of 30 rows"):
        load_buffer(_buffer(), folder, LAYOUT)


def test_a_dump_of_another_frame_is_a_refill_note(tmp_path):
    save_buffer(_filled(30), tmp_path / "buffer", frames=30)
    assert "holds no buffer dump of frame 60" in check_dump(tmp_path / "buffer", 60)
    assert "no buffer dump" in check_dump(tmp_path / "nothing", 60)


def test_a_buffer_dir_that_is_a_users_file_or_folder_is_never_displaced(tmp_path):
    user_file = tmp_path / "notes.txt"
    user_file.write_text("mine")
    with pytest.raises(CheckpointError, match=r"checkpoint\.buffer_dir=.*existing file"):
        save_buffer(_filled(30), user_file, frames=30)
    assert user_file.read_text() == "mine"
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder" / "thesis.tex").write_text("mine")
    with pytest.raises(CheckpointError, match=r"holds entries other than buffer dumps \(thesis"):
        check_writable(tmp_path / "folder", "checkpoint.buffer_dir")
    with pytest.raises(CheckpointError, match="holds entries other than buffer dumps"):
        save_buffer(_filled(30), tmp_path / "folder", frames=30)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder", "notes.txt"]
    assert [p.name for p in (tmp_path / "folder").iterdir()] == ["thesis.tex"]


def test_each_generation_stays_until_the_next_is_committed(tmp_path):
    directory = tmp_path / "buffer"
    save_buffer(_filled(30), directory, frames=30)
    save_buffer(_filled(40), directory, frames=40)  # beside the previous one, not over it
    assert sorted(p.name for p in directory.iterdir()) == ["frames-30", "frames-40"]
    assert check_dump(directory, 30) is None and check_dump(directory, 40) is None
    prune_dumps(directory, keep=40)  # once the checkpoint of frame 40 is in place
    assert [p.name for p in directory.iterdir()] == ["frames-40"]
    before = (directory / "frames-40" / "tensors.pt").read_bytes()
    save_buffer(_filled(50), directory, frames=40)  # the same frame: the dump is kept as it is
    assert (directory / "frames-40" / "tensors.pt").read_bytes() == before


def test_a_generation_left_half_written_by_a_crash_goes_at_the_next_prune(tmp_path):
    directory = tmp_path / "buffer"
    save_buffer(_filled(30), directory, frames=30)
    (directory / "frames-40.tmp-12345").mkdir()  # a crash while the tensors were written
    (directory / "frames-40.tmp-12345" / "tensors.pt").write_bytes(b"partial")
    assert "no buffer dump of frame 40" in check_dump(directory, 40)
    save_buffer(_filled(50), directory, frames=50)  # the leftover blocks nothing
    prune_dumps(directory, keep=50)
    assert [p.name for p in directory.iterdir()] == ["frames-50"]


def test_a_symlinked_buffer_dir_is_written_through_and_never_replaced(tmp_path):
    target = tmp_path / "cache"
    target.mkdir()
    link = tmp_path / "buffer"
    link.symlink_to(target)
    for frames in (30, 40, 50):
        save_buffer(_filled(frames), link, frames=frames)
        prune_dumps(link, keep=frames)
    assert link.is_symlink() and [p.name for p in target.iterdir()] == ["frames-50"]
    restored = _buffer()
    load_buffer(restored, dump_folder(link, 50), LAYOUT)
    assert len(restored) == 50


def test_a_path_where_no_file_can_be_created_is_refused_though_root_may_access_it():
    with pytest.raises(CheckpointError, match=r"^checkpoint\.buffer_dir='/proc/xyz/buf' is inv"):
        check_writable(Path("/proc/xyz/buf"), "checkpoint.buffer_dir")
    with pytest.raises(CheckpointError, match=r"^hydra\.run\.dir='/proc/xyz/run' is invalid: a f"):
        check_run_path(Path("/proc/xyz/run"), "hydra.run.dir")


# ------------------------------------------------------------ the checkpoint checks (fast tier)


def _agent(algo=None, hidden=(16,)):
    cfg = OmegaConf.structured(Config(algo=algo or CDPPConfig()))
    cfg.network.hidden_sizes = list(hidden)
    if "num_samples" in cfg.algo:  # CDPP's Monte Carlo sets, small
        cfg.algo.num_samples, cfg.algo.policy_num_samples = 4, 8
    return make_agent(cfg, 3, Bounded(-2.0, 2.0, (1,)), torch.device("cpu"))


def _checkpoint(agent) -> dict:
    return {
        "version": CHECKPOINT_VERSION,
        "frames": 300,
        "agent": agent.state_dict(),
        "rng": rng_state(),
        "config": {"algo": {"name": "cdpp"}, "env": {"name": "Pendulum-v1"}},
        "buffer_saved": False,
        "pending_updates": 0.0,
        "update_check_done": False,
        "wandb_id": None,
        "metrics_bytes": 0,
        "eval_pending": False,
    }


def _trained_agent():
    agent = _agent()
    batch = TensorDict(
        {
            "observation": torch.randn(8, 3),
            "action": torch.rand(8, 1) * 2 - 1,
            ("next", "observation"): torch.randn(8, 3),
            ("next", "reward"): torch.randn(8, 1),
            ("next", "done"): torch.zeros(8, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(8, 1, dtype=torch.bool),
        },
        [8],
    )
    agent.update(batch)  # the optimisers then hold moments
    return agent


def _nan_weight(state):
    loss = state["agent"]["loss"]
    key = next(k for k, v in loss.items() if v.is_floating_point())
    loss[key] = torch.full_like(loss[key], float("nan"))
    return state


def _pop(key):
    def damage(state):
        del state[key]
        return state

    return damage


def _set(key, value):
    def damage(state):
        state[key] = value
        return state

    return damage


DAMAGED = {
    "empty dict": (lambda s: {}, "no 'version' entry"),
    "bare tensor": (lambda s: torch.zeros(3), "holds a Tensor"),
    "no agent": (_pop("agent"), "no 'agent' entry"),
    "no rng": (_pop("rng"), "no 'rng' entry"),
    "frames as a string": (_set("frames", "300"), "'frames' is a str"),
    "negative frames": (_set("frames", -500), "frames=-500 is negative"),
    "rng of another kind": (_set("rng", {"torch": torch.zeros(3)}), "rng.torch"),
    "NaN weights": (_nan_weight, r"agent\.loss\..* is not finite"),
    "a newer version": (_set("version", CHECKPOINT_VERSION + 1), "version="),
}


@pytest.mark.parametrize("case", sorted(DAMAGED))
def test_a_damaged_checkpoint_is_refused_naming_the_entry(case, tmp_path):
    damage, message = DAMAGED[case]
    state = damage(_checkpoint(_trained_agent()))
    with pytest.raises(CheckpointError, match=message) as err:
        check_checkpoint(state, tmp_path / "last.pt", CHECKPOINT_VERSION)
    assert "last.pt" in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize(
    ("entry", "value", "message"),
    [
        ("frames", 2**70, r"frames=1180591620717411303424 is beyond what a run reaches"),
        (
            "pending_updates",
            1e12,
            r"pending_updates=1000000000000.0 is more than one batch owes .* 101\)",
        ),
    ],
)
def test_counters_beyond_what_a_run_reaches_are_refused(tmp_path, entry, value, message):
    cfg = OmegaConf.structured(Config(algo=CDPPConfig()))  # utd_ratio 1, batches of 100
    state = _checkpoint(_trained_agent())
    check_counters(state, cfg, tmp_path / "last.pt")
    check_counters({**state, "pending_updates": 101.0}, cfg, tmp_path / "last.pt")
    state[entry] = value
    with pytest.raises(CheckpointError, match=message):
        check_counters(state, cfg, tmp_path / "last.pt")


def test_a_sound_checkpoint_passes_every_check(tmp_path):
    agent = _trained_agent()
    state = check_checkpoint(_checkpoint(agent), tmp_path / "last.pt", CHECKPOINT_VERSION)
    check_agent_state(agent_layout(_agent()), state["agent"], tmp_path / "last.pt", "hint")


@pytest.mark.parametrize(
    ("other", "message"),
    [
        (lambda: _agent(hidden=(8,)), r"shape \(8, 3\), expected .* shape \(16, 3\)"),
        (lambda: _agent(algo=TD3Config()), "agent.loss"),
    ],
    ids=["other hidden sizes", "another algorithm"],
)
def test_an_agent_of_other_shapes_is_refused_naming_the_entry(tmp_path, other, message):
    saved = other().state_dict()
    with pytest.raises(CheckpointError, match=message):
        check_agent_state(agent_layout(_agent()), saved, tmp_path / "last.pt", "network...")


def test_optimiser_moments_of_another_shape_are_refused(tmp_path):
    saved = _trained_agent().state_dict()
    state = saved["optimizers"]["critic"]["state"]
    first = next(iter(state))
    state[first]["exp_avg"] = torch.zeros(7)
    with pytest.raises(CheckpointError, match=r"optimizers\.critic\.state\..*exp_avg"):
        check_agent_state(agent_layout(_agent()), saved, tmp_path / "last.pt", "hint")


def test_a_metrics_file_that_is_not_ours_is_refused(tmp_path):
    path = tmp_path / "metrics.csv"
    path.write_text("step,key,value\n100,eval/return,1.0\n")
    assert len(check_metrics(path)) == 2
    path.write_text("a,b\n1,2\n")
    with pytest.raises(CheckpointError, match="metrics.csv.*header"):
        check_metrics(path)
    path.write_text("step,key,value\nten,eval/return,1.0\n")
    with pytest.raises(CheckpointError, match="line 2"):
        check_metrics(path)


# ---------------------------------------------------------------- real run directories (slow)

SHORT = [
    "env=Pendulum-v1",
    "collector.init_random_frames=100",
    "collector.frames_per_batch=100",
    "logger.eval_iter=200",
    "logger.eval_episodes=1",
    "env.max_episode_steps=100",
    "network.hidden_sizes=[16]",
    "algo.num_samples=4",
    "algo.policy_num_samples=8",
    "checkpoint.interval=200",
]


def _env() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "offline", "WANDB_SILENT": "true"}


def _run(script: Path, *args: str, cwd: Path, timeout: int = 240, **kw):
    if not kw:  # a process set up otherwise (preexec_fn) starts a new interpreter
        return forked.run(script, *args, env=_env(), cwd=cwd, timeout=timeout)
    return subprocess.run(
        [sys.executable, str(script), *args],
        cwd=cwd,
        # Under a file-size limit a bytecode cache would be cut short, and break later imports.
        env={**_env(), "PYTHONDONTWRITEBYTECODE": "1"},
        capture_output=True,
        text=True,
        timeout=timeout,
        **kw,
    )


def _snapshot(run_dir: Path) -> dict[str, bytes]:
    files = [run_dir / "metrics.csv", run_dir / "config.yaml", *run_dir.glob("checkpoints/**/*")]
    return {str(p.relative_to(run_dir)): p.read_bytes() for p in files if p.is_file()}


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    """One real run of 300 frames with its buffer saved; each case damages a copy of it."""
    tmp = tmp_path_factory.mktemp("rundir")
    run_dir = tmp / "run"
    proc = _run(
        TRAIN,
        *SHORT,
        "collector.total_frames=300",
        "checkpoint.save_buffer=true",
        f"hydra.run.dir={run_dir}",
        cwd=tmp,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return run_dir


def _edit_checkpoint(edit):
    def damage(run_dir: Path) -> None:
        path = run_dir / "checkpoints" / "last.pt"
        torch.save(edit(load_checkpoint(path)), path)

    return damage


def _edit_config(edit):
    def damage(run_dir: Path) -> None:
        path = run_dir / "config.yaml"
        path.write_bytes(edit(path.read_bytes()))

    return damage


def _plant(relative: str, how: str):
    def damage(run_dir: Path) -> None:
        path = run_dir / relative
        payload = Payload(run_dir.parent / "executed")
        if how == "pickle":
            with open(path, "wb") as f:
                pickle.dump(payload, f)
        else:
            torch.save(payload if relative.endswith("last.pt") else {"0": payload}, path)

    return damage


def _other_shapes(state):
    loss = state["agent"]["loss"]
    key = next(k for k, v in loss.items() if v.ndim == 2)
    loss[key] = torch.zeros(loss[key].shape[0] + 1, loss[key].shape[1])
    return state


RESUME_CASES = {
    # The checkpoint (each names last.pt and the entry).
    "empty dict": (_edit_checkpoint(lambda s: {}), "'version' entry"),
    "bare tensor": (_edit_checkpoint(lambda s: torch.zeros(3)), "holds a Tensor"),
    "no agent": (_edit_checkpoint(_pop("agent")), "'agent' entry"),
    "no rng": (_edit_checkpoint(_pop("rng")), "'rng' entry"),
    "frames as a string": (_edit_checkpoint(_set("frames", "300")), "'frames' is a str"),
    "negative frames": (_edit_checkpoint(_set("frames", -500)), "frames=-500"),
    "other shapes": (_edit_checkpoint(_other_shapes), "expected torch.float32 of shape"),
    "NaN weights": (_edit_checkpoint(_nan_weight), "is not finite"),
    "pending updates of a million batches": (
        _edit_checkpoint(_set("pending_updates", 1e12)),
        "pending_updates=1000000000000.0 is more than one batch owes",
    ),
    # config.yaml (each names config.yaml).
    "unknown key": (_edit_config(lambda b: b + b"\nsurprise: 1\n"), "config.yaml"),
    "malformed YAML": (_edit_config(lambda b: b + b"\n  : [unclosed\n"), "config.yaml"),
    "a list": (_edit_config(lambda b: b"- 1\n- 2\n"), "holds a ListConfig"),
    "binary garbage": (_edit_config(lambda b: bytes(range(256)) * 4), "config.yaml"),
    "another algorithm": (
        _edit_config(lambda b: b.replace(b"name: cdpp", b"name: ddpg")),
        "config.yaml",
    ),
    "another task": (
        _edit_config(lambda b: b.replace(b"name: Pendulum-v1", b"name: Swimmer-v5")),
        "env.name='Pendulum-v1'",
    ),
    "other hidden sizes": (
        _edit_config(lambda b: b.replace(b"- 16", b"- 24")),
        "network.hidden_sizes",
    ),
    # Planted pickles: none executes (the marker), each is refused by name.
    "pickle as last.pt": (_plant("checkpoints/last.pt", "torch"), "last.pt"),
    "pickle as prefetch.pkl": (
        _plant("checkpoints/buffer/frames-300/prefetch.pkl", "pickle"),
        "prefetch.pkl",
    ),
    "pickle as the dump's tensors": (
        _plant("checkpoints/buffer/frames-300/tensors.pt", "torch"),
        "tensors.pt",
    ),
    # A dump unlike what the run stores (each names tensors.pt and the entry).
    "a dump with a wider observation": (
        lambda d: _rewrite_tensor(
            d / "checkpoints" / "buffer" / "frames-300", ["observation"], _wider
        ),
        "entry observation is torch.float32 of shape (5,)",
    ),
    "a dump with a renamed key": (
        lambda d: _rename_key(
            d / "checkpoints" / "buffer" / "frames-300", ["observation"], ["obs"]
        ),
        "not stored by this run ['obs']",
    ),
    "a dump with NaN rewards": (
        lambda d: _rewrite_tensor(
            d / "checkpoints" / "buffer" / "frames-300", ["next", "reward"], _nan_in_row_0
        ),
        "entry next/reward holds NaN",
    ),
    "pickle as the dump's JSON": (
        _plant("checkpoints/buffer/frames-300/buffer.json", "pickle"),
        "buffer.json",
    ),
}


#: Cases also run through the command line in a subprocess (exit code, stderr, no traceback): one
#: of each kind. Every case runs in-process through launch.main, as examples/cdpp.py calls it.
SUBPROCESS_CASES = ("pickle as last.pt", "malformed YAML", "a dump with NaN rewards")


class _Refusal:
    """What assert_one_error_line reads of a finished process: its exit code and its stderr."""

    def __init__(self, returncode: int, stderr: str) -> None:
        self.returncode, self.stderr = returncode, stderr


def _main_in_process(overrides: list[str], output_dir: Path, capsys) -> _Refusal:
    """``launch.main`` on the config Hydra composes from ``overrides``, in this process.

    The same body as ``examples/cdpp.py`` runs (Hydra's runtime config is set as a Hydra run
    sets it), without a new interpreter per case: seconds saved per damaged directory.
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import open_dict

    from torchrl_cdpp.app.hydra_store import config_dir, register_configs
    from torchrl_cdpp.app.launch import main

    register_configs()
    GlobalHydra.instance().clear()
    # main sets MUJOCO_GL for its process (launch._quiet_simulators): this test's must not
    # keep it, or a later video test in the same process cannot render.
    environ = dict(os.environ)
    try:
        with initialize_config_dir(str(config_dir()), version_base="1.3"):
            cfg = compose("config", overrides=overrides, return_hydra_config=True)
        with open_dict(cfg):
            cfg.hydra.runtime.output_dir = str(output_dir)
            HydraConfig.instance().set_config(cfg)
            del cfg["hydra"]
        capsys.readouterr()
        code = 0
        try:
            main(cfg)
        except SystemExit as err:
            code = err.code
    finally:
        GlobalHydra.instance().clear()
        os.environ.clear()
        os.environ.update(environ)
    return _Refusal(code, capsys.readouterr().err)


@pytest.mark.slow
@pytest.mark.parametrize("case", list(RESUME_CASES))
def test_a_damaged_run_directory_is_refused_by_name_and_left_unchanged(
    finished_run, tmp_path, case, capsys
):
    damage, name = RESUME_CASES[case]
    run_dir = tmp_path / "run"
    shutil.copytree(finished_run, run_dir)
    damage(run_dir)
    before = _snapshot(run_dir)
    overrides = [f"resume={run_dir}", "collector.total_frames=400"]
    assert_one_error_line(_main_in_process(overrides, tmp_path / "u", capsys), name)
    if case in SUBPROCESS_CASES:
        proc = _run(TRAIN, *overrides, f"hydra.run.dir={tmp_path / 'u'}", cwd=tmp_path)
        assert_one_error_line(proc, name)
    assert _snapshot(run_dir) == before
    assert not (tmp_path / "executed").exists()
    assert not (tmp_path / "u" / "metrics.csv").exists()


@pytest.mark.slow
def test_a_buffer_dir_that_is_a_file_is_refused_before_the_run(tmp_path):
    user_file = tmp_path / "notes.txt"
    user_file.write_text("mine")
    run_dir = tmp_path / "run"
    proc = _run(
        TRAIN,
        *SHORT,
        "collector.total_frames=300",
        "checkpoint.save_buffer=true",
        f"checkpoint.buffer_dir={user_file}",
        f"hydra.run.dir={run_dir}",
        cwd=tmp_path,
    )
    assert_one_error_line(proc, "checkpoint.buffer_dir")
    assert user_file.read_text() == "mine" and not (tmp_path / "notes.txt.old").exists()
    assert not (run_dir / "metrics.csv").exists() and not (run_dir / "checkpoints").exists()


@pytest.mark.slow
def test_a_buffer_dir_where_nothing_can_be_written_is_refused_before_the_run(tmp_path):
    run_dir = tmp_path / "run"
    proc = _run(
        TRAIN,
        *SHORT,
        "collector.total_frames=300",
        "checkpoint.save_buffer=true",
        "checkpoint.buffer_dir=/proc/xyz/buf",
        f"hydra.run.dir={run_dir}",
        cwd=tmp_path,
    )
    assert_one_error_line(proc, "checkpoint.buffer_dir='/proc/xyz/buf' is invalid")
    assert not (run_dir / "metrics.csv").exists() and not (run_dir / "checkpoints").exists()


def _file_size_limit(limit: int):
    def preexec() -> None:
        # Past the limit a write fails with EFBIG instead of the process being killed.
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return preexec


@pytest.mark.slow
def test_a_checkpoint_that_cannot_be_written_is_one_line_and_keeps_the_last_one(
    finished_run, tmp_path
):
    run_dir = tmp_path / "run"
    shutil.copytree(finished_run, run_dir, ignore=shutil.ignore_patterns("buffer"))
    checkpoint = run_dir / "checkpoints" / "last.pt"
    before = checkpoint.read_bytes()
    proc = _run(
        TRAIN,
        f"resume={run_dir}",
        "collector.total_frames=500",
        "checkpoint.save_buffer=false",
        f"hydra.run.dir={tmp_path / 'u'}",
        cwd=tmp_path,
        preexec_fn=_file_size_limit(len(before) // 2),
    )
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and "last.pt" in errors[0] and "could not be written" in errors[0]
    assert checkpoint.read_bytes() == before
    assert [p.name for p in checkpoint.parent.iterdir()] == ["last.pt"]  # no temporary left
    assert "400,eval/return" in (run_dir / "metrics.csv").read_text()  # the rows of the resume


@pytest.mark.slow
def test_metrics_that_cannot_be_appended_mid_run_are_one_line_and_recorded(tmp_path):
    # The file-size limit stops metrics.csv part-way through the run, before any checkpoint
    # (only the last one is due): one line, whole rows, and status.json says why it stopped.
    run_dir, limit = tmp_path / "run", 8000  # Hydra's records fit
    proc = _run(
        TRAIN,
        *SHORT,
        "collector.total_frames=3000",
        "checkpoint.interval=100000",
        f"hydra.run.dir={run_dir}",
        cwd=tmp_path,
        preexec_fn=_file_size_limit(limit),
    )
    assert_one_error_line(proc, "metrics.csv' could not be appended to")
    text = (run_dir / "metrics.csv").read_text()
    assert len(text) <= limit and text.endswith("\n")
    assert all(len(line.split(",")) == 3 for line in text.splitlines())
    status = json.loads((run_dir / "status.json").read_text())
    assert status["status"] == "stopped" and "could not be appended to" in status["reason"]
    assert 0 < status["frames"] < 3000


@pytest.mark.slow
def test_sigterm_stops_within_an_update_and_the_resume_runs_the_rest(tmp_path):
    # 10 updates per frame: the second batch of 100 frames is 1000 updates, seconds of work.
    # The buffer is saved so that the resumed run updates at once (no refill).
    run_dir = tmp_path / "run"
    args = [
        *SHORT,
        "optim.utd_ratio=10",
        "logger.eval_iter=1000",
        "checkpoint.interval=1000",
        "checkpoint.save_buffer=true",
    ]
    proc = forked.start(
        TRAIN,
        *args,
        "collector.total_frames=200",
        f"hydra.run.dir={run_dir}",
        env=_env(),
        cwd=tmp_path,
    )
    metrics = run_dir / "metrics.csv"
    deadline = time.monotonic() + 180
    while not (metrics.exists() and "\n100," in metrics.read_text()):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1][-3000:]
        time.sleep(0.1)
    time.sleep(1.0)  # well inside the 1000 updates of the second batch
    proc.send_signal(signal.SIGTERM)
    sent = time.monotonic()
    out, err = proc.communicate(timeout=60)
    assert time.monotonic() - sent < 10, "the stop waited for the batch's updates"
    assert proc.returncode == 0, err[-3000:]
    assert "SIGTERM" in out
    state = load_checkpoint(run_dir / "checkpoints" / "last.pt")
    assert state["frames"] == 200 and state["pending_updates"] > 0
    done = state["agent"]["num_updates"]
    assert done + state["pending_updates"] == 1000
    resumed = _run(
        TRAIN,
        f"resume={run_dir}",
        "collector.total_frames=300",
        "optim.utd_ratio=10",
        f"hydra.run.dir={tmp_path / 'u'}",
        cwd=tmp_path,
    )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    final = load_checkpoint(run_dir / "checkpoints" / "last.pt")
    # None lost: the pending updates ran, then the third batch's 1000.
    assert final["frames"] == 300 and final["agent"]["num_updates"] == 2000
    assert final["pending_updates"] == 0


def _evaluate_cases(run_dir: Path) -> dict:
    good = load_checkpoint(run_dir / "checkpoints" / "last.pt")
    garbage = {**good, "agent": {"loss": {"w": torch.zeros(2)}}}
    return {
        "/etc/passwd": (Path("/etc/passwd"), "unreadable"),
        "empty dict": ({}, "'version' entry"),
        "bare tensor": (torch.zeros(3), "holds a Tensor"),
        "garbage agent": (garbage, "agent.optimizers is missing"),
        "NaN weights": (
            _nan_weight(
                dict(good, agent=load_checkpoint(run_dir / "checkpoints" / "last.pt")["agent"])
            ),
            "is not finite",
        ),
    }


@pytest.mark.slow
def test_evaluate_refuses_what_a_resume_refuses(finished_run, tmp_path, monkeypatch):
    # Each case in this process (tests/app/command_line.py); the first also as a real process.
    for i, (case, (content, name)) in enumerate(_evaluate_cases(finished_run).items()):
        if isinstance(content, Path):
            path = content
        else:
            path = tmp_path / f"{case.replace(' ', '_')}.pt"
            save_checkpoint(content, path)
        args = (f"checkpoint={path}", "episodes=1", f"hydra.run.dir={tmp_path / 'eval'}")
        runs = [run_command_line(EVALUATE, *args, monkeypatch=monkeypatch)]
        if i == 0:
            runs.append(_run(EVALUATE, *args, cwd=tmp_path))
        for proc in runs:
            assert_one_error_line(proc, name)
            if case == "garbage agent":  # no config.yaml beside it: the message reads none
                assert "config.yaml" not in proc.stderr and "its own config" in proc.stderr


@pytest.mark.parametrize(
    ("name", "before_the_key"), [("sac", "smooth_l1"), ("td3", "smooth_l1"), ("ddpg", "l2")]
)
def test_a_saved_config_without_loss_function_resumes_on_the_loss_it_trained_with(
    tmp_path, name, before_the_key
):
    # Runs saved before algo.loss_function existed trained on TorchRL's defaults: Huber for TD3
    # and SAC. Today's default (l2) would change their critic mid-run; a recorded value stays.
    cfg = OmegaConf.structured(Config(algo=get_algorithm(name).config()))
    saved = OmegaConf.to_container(cfg)
    del saved["algo"]["loss_function"]
    (tmp_path / "config.yaml").write_text(OmegaConf.to_yaml(saved))
    assert load_run_config(tmp_path / "config.yaml", "resume").algo.loss_function == before_the_key
    saved["algo"]["loss_function"] = "l1"
    (tmp_path / "config.yaml").write_text(OmegaConf.to_yaml(saved))
    assert load_run_config(tmp_path / "config.yaml", "resume").algo.loss_function == "l1"
