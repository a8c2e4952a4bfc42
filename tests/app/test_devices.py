"""algo.mc_dtype: the auto choice (bfloat16 matrix units or not) and the wiring into the agent."""

from __future__ import annotations

import os

import pytest
import torch
from omegaconf import OmegaConf
from torchrl.data import Bounded

from torchrl_cdpp.app import hydra_store
from torchrl_cdpp.app.agents import make_agent
from torchrl_cdpp.app.algorithms import CDPPConfig, cdpp
from torchrl_cdpp.app.algorithms.cdpp import MC_DTYPE_NAMES, resolve_mc_dtype
from torchrl_cdpp.app.config import Config
from torchrl_cdpp.app.devices import bf16_matmul_units, cpu_flags

CPU = torch.device("cpu")

# lscpu's flags on the project's reference machine (AMD EPYC, Zen 4, KVM guest): AVX512-BF16,
# no AMX.
REFERENCE_CPU_FLAGS = (
    "fpu vme de pse tsc msr pae mce cx8 apic sep mtrr pge mca cmov pat pse36 clflush mmx fxsr sse "
    "sse2 ht syscall nx mmxext fxsr_opt pdpe1gb rdtscp lm constant_tsc rep_good nopl xtopology "
    "nonstop_tsc cpuid extd_apicid tsc_known_freq pni pclmulqdq ssse3 fma cx16 pcid sse4_1 sse4_2 "
    "x2apic movbe popcnt tsc_deadline_timer aes xsave avx f16c rdrand hypervisor lahf_lm "
    "cmp_legacy cr8_legacy abm sse4a misalignsse 3dnowprefetch osvw topoext cpuid_fault vmmcall "
    "fsgsbase tsc_adjust bmi1 avx2 smep bmi2 erms invpcid avx512f avx512dq rdseed adx smap "
    "avx512ifma clflushopt clwb avx512cd sha_ni avx512bw avx512vl xsaveopt xsavec xgetbv1 xsaves "
    "avx512_bf16 clzero xsaveerptr arat avx512vbmi umip avx512_vbmi2 gfni vaes vpclmulqdq "
    "avx512_vnni avx512_bitalg avx512_vpopcntdq rdpid fsrm"
)
SAPPHIRE_RAPIDS = "avx512f avx512_bf16 avx512_fp16 amx_bf16 amx_tile amx_int8"
HASWELL = "fpu sse sse2 avx fma avx2 f16c"


@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        (REFERENCE_CPU_FLAGS, torch.bfloat16),
        (SAPPHIRE_RAPIDS, torch.bfloat16),
        ("avx512f amx_bf16 amx_tile", torch.bfloat16),
        ("avx512f avx512bw avx512vl avx512_vnni", torch.float32),  # AVX-512 without BF16
        (HASWELL, torch.float32),
        ("", torch.float32),
    ],
)
def test_auto_picks_bfloat16_only_with_bf16_matrix_units(flags, expected):
    assert resolve_mc_dtype("auto", CPU, flags=flags) is expected


def test_cpuinfo_text_is_read_like_a_flags_string():
    text = f"processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: {REFERENCE_CPU_FLAGS}\n\n"
    assert "avx512_bf16" in cpu_flags(text) and "amx_bf16" not in cpu_flags(text)
    assert bf16_matmul_units(CPU, text) == "CPU flags avx512_bf16"
    assert cpu_flags("processor\t: 0\n") == set()


def test_explicit_names_are_taken_as_they_are():
    assert resolve_mc_dtype("float32", CPU, flags=SAPPHIRE_RAPIDS) is torch.float32
    assert resolve_mc_dtype("bfloat16", CPU, flags=HASWELL) is torch.bfloat16
    with pytest.raises(ValueError, match="mc_dtype"):
        resolve_mc_dtype("float16", CPU)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks a machine without CUDA")
def test_auto_on_a_cuda_device_without_cuda_is_float32():
    assert resolve_mc_dtype("auto", torch.device("cuda")) is torch.float32


def test_auto_logs_its_choice_once(capsys):
    resolve_mc_dtype("auto", CPU, flags=REFERENCE_CPU_FLAGS, log=True)
    resolve_mc_dtype("bfloat16", CPU, log=True)  # explicit: nothing to explain
    lines = capsys.readouterr().out.splitlines()
    assert lines == ["algo.mc_dtype=auto: bfloat16 (CPU flags avx512_bf16)"]
    resolve_mc_dtype("auto", CPU, flags=HASWELL, log=True)
    assert "float32 (no bfloat16 matrix units" in capsys.readouterr().out


def test_config_names_match_the_resolver():
    assert cdpp.MC_DTYPES == (*MC_DTYPE_NAMES, "auto")
    assert CDPPConfig().mc_dtype == "float32"  # the app's default stays float32


def agent(mc_dtype: str):
    cfg = OmegaConf.structured(Config(algo=CDPPConfig(mc_dtype=mc_dtype)))
    cfg.network.hidden_sizes = [16, 16]
    return make_agent(cfg, 3, Bounded(-torch.ones(2), torch.ones(2), (2,)), CPU)


@pytest.mark.parametrize(
    ("name", "dtype"), [("float32", torch.float32), ("bfloat16", torch.bfloat16)]
)
def test_the_agents_loss_and_target_get_the_dtype(name, dtype):
    loss = agent(name).loss
    assert loss.mc_dtype is dtype and loss.value_estimator.mc_dtype is dtype


def test_auto_in_the_agent_follows_this_machine(capsys):
    loss = agent("auto").loss
    expected = torch.bfloat16 if bf16_matmul_units(CPU) else torch.float32
    assert loss.mc_dtype is expected
    assert capsys.readouterr().out.count("algo.mc_dtype=auto: ") == 1


def test_compile_on_cpu_uses_eagers_random_numbers():
    # Inductor's own CPU normals cost ~2 ms per CDPP update; the eager generator 0.09 ms.
    import torch._inductor.config as inductor_config

    with inductor_config.patch(fallback_random=False):
        learner = agent("float32")
        learner.compile()  # lazy: nothing is compiled until the first update
        assert inductor_config.fallback_random is True


def test_the_saved_config_records_what_auto_picked_on_this_machine(tmp_path, capsys):
    # A run resumed or evaluated on another machine must keep the precision it trained with.
    from hydra import compose, initialize_config_dir

    from torchrl_cdpp.app.launch import prepare_run

    hydra_store.register_configs()
    with initialize_config_dir(version_base="1.3", config_dir=str(hydra_store.config_dir())):
        cfg = compose("config", overrides=["env=Pendulum-v1", "algo.mc_dtype=auto"])
    cfg, run_dir, (lock,) = prepare_run(cfg, tmp_path / "run", [])
    os.close(lock)
    # What the run saves once it is built (trainer.start writes this very text).
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    picked = str(resolve_mc_dtype("auto", CPU)).removeprefix("torch.")
    assert OmegaConf.load(run_dir / "config.yaml").algo.mc_dtype == picked == cfg.algo.mc_dtype
    assert f"algo.mc_dtype=auto: {picked}" in capsys.readouterr().out
    # Resuming with the same command line (algo.mc_dtype=auto again) is not a change of the run.
    (run_dir / "checkpoints").mkdir()
    (run_dir / "checkpoints" / "last.pt").touch()  # prepare_run only checks that it exists
    overrides = ["env=Pendulum-v1", "algo.mc_dtype=auto", f"resume={run_dir}"]
    with initialize_config_dir(version_base="1.3", config_dir=str(hydra_store.config_dir())):
        again = compose("config", overrides=overrides)
    resumed, _, (lock,) = prepare_run(again, tmp_path / "elsewhere", overrides)
    os.close(lock)
    assert resumed.algo.mc_dtype == picked
