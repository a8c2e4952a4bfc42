"""Behaviour is unchanged: short runs give the same ``metrics.csv`` as the reference commit.

On CPU with one thread the same seeds give bit-identical metrics (the ``time/`` keys aside, which
are wall-clock measurements). The reference runs were recorded at the commit named in
``tests/data/behaviour/recorded.json``, which also lists their commands and the machine and
library versions they were recorded with.

Floats can differ between CPUs and between library builds (other kernels, other summation
orders), so the committed files are the reference only where this machine's signature equals a
recorded one. Anywhere else the test runs the reference commit's own code (exported with
``git archive``) on this machine and compares with that; without that commit in the git history
(a shallow clone) it skips and says why.

To record again (after a deliberate change of behaviour), from the repository root::

    OMP_NUM_THREADS=1 python -m tests.app.test_behaviour <commit>

which runs ``<commit>``'s code and rewrites ``tests/data/behaviour/``.
"""

from __future__ import annotations

import csv
import json
import os
import platform
import shutil
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "tests" / "data" / "behaviour"
RECORDED = DATA / "recorded.json"

# What a reference run needs from the tree of a commit.
TREE_PATHS = ("torchrl_cdpp", "examples", "conf")

# Short Pendulum runs that still exercise every phase: random warm-up frames, updates, two
# evaluations with the diagnostics (overestimation, then policy_shift), checkpoints.
COMMON = [
    "env=Pendulum-v1",
    "collector.init_random_frames=300",
    "collector.frames_per_batch=100",
    "logger=csv",
    "logger.eval_iter=500",
    "logger.eval_episodes=1",
    "network.hidden_sizes=[64,64]",
    "replay_buffer.size=5000",
]
FULL = ["collector.total_frames=1000", "checkpoint.interval=500"]

#: Each scenario: the invocations of examples/cdpp.py, in order, in one run directory
#: (``{run_dir}`` is replaced by it; ``hydra.run.dir={run_dir}`` is added to each).
SCENARIOS: dict[str, list[list[str]]] = {
    # The defaults of algo=cdpp on a Gymnasium task: the paper's fixed eta and beta, Boltzmann
    # sampling of the exploring actions.
    "cdpp": [[*COMMON, *FULL, "algo=cdpp", "seed=3"]],
    # TD3: policy delay 2, so half of the updates return no actor terms.
    "td3": [[*COMMON, *FULL, "algo=td3", "seed=5"]],
    # Automatic eta and beta; a run of 600 frames, continued to 1000 with resume= and the saved
    # buffer: the restore of networks, optimisers, temperatures, RNG states and replay buffer.
    "cdpp_auto_resume": [
        [
            *COMMON,
            "algo=cdpp",
            "algo.eta=auto",
            "algo.beta=auto",
            "seed=4",
            "collector.total_frames=600",
            "checkpoint.interval=300",
            "checkpoint.save_buffer=true",
        ],
        ["resume={run_dir}", "collector.total_frames=1000"],
    ],
}

ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "WANDB_MODE": "offline"}
COMMAND = (
    "PYTHONPATH=<tree of the commit> python <tree>/examples/cdpp.py <each scenario's args> "
    "hydra.run.dir=<run dir>, with the environment above; recorded by "
    "`python -m tests.app.test_behaviour <commit>`"
)


def _isa_flags() -> list[str]:
    """The CPU's vector-instruction flags (what picks the kernels), from /proc/cpuinfo."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return []
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            return sorted(f for f in value.split() if f.startswith(("avx", "amx", "fma", "sse")))
    return []


def _cpu_model() -> str:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name":
            return value.strip()
    return platform.processor()


def signature() -> dict:
    """What the floats of a run depend on besides the code: the CPU and the library builds."""
    import gymnasium
    import numpy
    import tensordict
    import torch
    import torchrl

    return {
        "cpu_model": _cpu_model(),
        "cpu_isa_flags": _isa_flags(),
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "numpy": numpy.__version__,
        "gymnasium": gymnasium.__version__,
    }


def export_tree(commit: str, dest: Path) -> Path:
    """``git archive`` of the commit's code into ``dest`` (what a run of that commit imports)."""
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", "--format=tar", commit, *TREE_PATHS],
        capture_output=True,
        check=True,
    )
    dest.mkdir(parents=True, exist_ok=True)
    tar_path = dest / "tree.tar"
    tar_path.write_bytes(archive.stdout)
    with tarfile.open(tar_path) as tar:
        # The "data" filter (Python >= 3.12 and the 3.10/3.11 security releases) where it exists.
        if hasattr(tarfile, "data_filter"):
            tar.extractall(dest, filter="data")
        else:
            tar.extractall(dest)  # noqa: S202 - this repository's own commit
    tar_path.unlink()
    return dest


def run_scenario(tree: Path, name: str, workdir: Path, timeout: int = 600) -> Path:
    """Runs a scenario with the code of ``tree``; returns its ``metrics.csv``."""
    run_dir = workdir / name
    env = {**os.environ, **ENV}
    env["PYTHONPATH"] = os.pathsep.join([str(tree), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    where = subprocess.run(
        [sys.executable, "-c", "import torchrl_cdpp; print(torchrl_cdpp.__file__)"],
        cwd=workdir,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    imported = Path(where.stdout.strip()).resolve()
    assert imported.is_relative_to(tree.resolve()), f"{imported} is not the code of {tree}"
    for args in SCENARIOS[name]:
        args = [arg.replace("{run_dir}", str(run_dir)) for arg in args]
        proc = subprocess.run(
            [sys.executable, str(tree / "examples" / "cdpp.py"), *args, f"hydra.run.dir={run_dir}"],
            cwd=workdir,
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
        assert proc.returncode == 0, f"{name} {args}: {proc.stderr[-3000:]}"
    return run_dir / "metrics.csv"


def compared_rows(path: Path) -> list[tuple[str, str, str]]:
    """The rows of a ``metrics.csv`` as written (exact float reprs), ``time/`` keys left out."""
    with open(path, newline="") as f:
        rows = [tuple(row) for row in csv.reader(f)]
    assert rows and rows[0] == ("step", "key", "value"), f"{path} has no metrics header"
    return [row for row in rows[1:] if not row[1].startswith("time/")]


def first_difference(got: list, expected: list) -> str | None:
    """None when equal, else a one-line description of the first differing row."""
    for i, (a, b) in enumerate(zip(got, expected, strict=False)):
        if a != b:
            return f"row {i + 1}: got {a}, expected {b}"
    if len(got) != len(expected):
        return f"{len(got)} rows (time/ keys aside), expected {len(expected)}"
    return None


def _record() -> dict:
    return json.loads(RECORDED.read_text())


def _differences(here: dict, recorded: list[dict]) -> str:
    """How this machine's signature differs from the closest recorded one."""
    closest = min(recorded, key=lambda sig: sum(sig.get(k) != v for k, v in here.items()))
    return ", ".join(
        f"{key} {value!r}, recorded {closest.get(key)!r}"
        for key, value in here.items()
        if closest.get(key) != value
    )


def test_the_recorded_commands_are_the_scenarios_here():
    # Changing a command without recording again would compare different runs.
    assert _record()["scenarios"] == SCENARIOS


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict[str, Path]:
    """Where each scenario's reference ``metrics.csv`` is: committed, or run here."""
    record = _record()
    here = signature()
    force = os.environ.get("CDPP_BEHAVIOUR_REGENERATE") == "1"
    if here in record["signatures"] and not force:
        return {name: DATA / name / "metrics.csv" for name in SCENARIOS}
    commit = record["commit"]
    known = shutil.which("git") is not None and (
        subprocess.run(
            ["git", "-C", str(ROOT), "cat-file", "-e", f"{commit}^{{commit}}"],
            capture_output=True,
        ).returncode
        == 0
    )
    if not known:
        why = "CDPP_BEHAVIOUR_REGENERATE=1" if force else _differences(here, record["signatures"])
        pytest.skip(
            f"the committed references do not apply here ({why}), and the reference commit "
            f"{commit[:12]} is not in this clone's git history to rerun it (a shallow clone? "
            "git fetch --unshallow)"
        )
    tmp = tmp_path_factory.mktemp("reference")
    tree = export_tree(commit, tmp / "tree")
    return {name: run_scenario(tree, name, tmp) for name in SCENARIOS}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_metrics_are_bit_identical_to_the_reference(name, reference, tmp_path):
    got = compared_rows(run_scenario(ROOT, name, tmp_path))
    expected = compared_rows(reference[name])
    # The reference holds a real run: updates, evaluations and the diagnostics.
    keys = {key for _, key, _ in expected}
    assert {"train/loss_value", "train/loss_actor", "eval/return", "diag/overestimation"} <= keys
    difference = first_difference(got, expected)
    assert difference is None, f"{name}: behaviour changed: {difference}"


def main(argv: list[str]) -> None:
    """``<commit>``: records the scenarios at that commit into tests/data/behaviour/.

    ``--add-signature``: reruns the recorded commit here and, if every file is the same as the
    committed one, adds this machine's signature to recorded.json (e.g. for another TorchRL).
    """
    if os.environ.get("OMP_NUM_THREADS") != "1":
        sys.exit("run with OMP_NUM_THREADS=1")
    add = argv[:1] == ["--add-signature"]
    commit = _record()["commit"] if add else (argv[0] if argv else "HEAD")
    full = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", f"{commit}^{{commit}}"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    with tempfile.TemporaryDirectory() as tmp:
        tree = export_tree(full, Path(tmp) / "tree")
        for name in SCENARIOS:
            metrics = run_scenario(tree, name, Path(tmp))
            if add:
                difference = first_difference(
                    compared_rows(metrics), compared_rows(DATA / name / "metrics.csv")
                )
                if difference is not None:
                    sys.exit(f"{name} differs here from the committed file: {difference}")
            else:
                (DATA / name).mkdir(parents=True, exist_ok=True)
                (DATA / name / "metrics.csv").write_bytes(metrics.read_bytes())
            print(f"{'reproduced' if add else 'recorded'} {name}", flush=True)
    if add:
        record = _record()
        if signature() not in record["signatures"]:
            record["signatures"].append(signature())
    else:
        record = {
            "commit": full,
            "environment": ENV,
            "command": COMMAND,
            "scenarios": SCENARIOS,
            "signatures": [signature()],
        }
    RECORDED.write_text(json.dumps(record, indent=1) + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])
