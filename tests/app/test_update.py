"""The split update of the app's Agent: a critic step, then an actor-and-targets step.

Each step takes only the batch (no flag a CUDA graph would freeze at capture), the policy delay
is a Python branch between them, and the trainer averages each term over the updates that
returned it.
"""

from __future__ import annotations

import inspect
import warnings

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_cdpp.app.agents import Agent, make_agent, mean_over_updates
from torchrl_cdpp.app.algorithms import names
from torchrl_cdpp.app.config import structured_config

SPEC = Bounded(-torch.ones(2), torch.ones(2), (2,))
N_OBS, BATCH = 3, 8


def make(name: str, **optim) -> Agent:
    """A small agent for ``algo.name=name`` with the app's defaults (eta / beta auto for CDPP)."""
    cfg = structured_config(OmegaConf.create({"algo": {"name": name}}))
    cfg.network.hidden_sizes = [16]
    for key, value in optim.items():
        cfg.optim[key] = value
    return make_agent(cfg, N_OBS, SPEC, torch.device("cpu"))


def make_batch(reward_scale: float = 1.0) -> TensorDict:
    return TensorDict(
        {
            "observation": torch.randn(BATCH, N_OBS),
            "action": SPEC.rand((BATCH,)),
            ("next", "observation"): torch.randn(BATCH, N_OBS),
            ("next", "reward"): reward_scale * torch.randn(BATCH, 1),
            ("next", "done"): torch.zeros(BATCH, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(BATCH, 1, dtype=torch.bool),
        },
        [BATCH],
    )


def _snapshot(agent: Agent) -> dict[str, TensorDict]:
    loss = agent.loss
    return {
        "critic": agent.critic_params.clone(),
        "actor": loss.actor_network_params.clone(),
        "target_actor": loss.target_actor_network_params.clone(),
        "target_critic": loss.target_qvalue_network_params.clone(),
    }


def _moved(before: TensorDict, after: TensorDict) -> bool:
    return any(
        not torch.equal(a, b)
        for a, b in zip(before.values(True, True), after.values(True, True), strict=True)
    )


def assert_td3_cadence(agent: Agent, updates: int = 4) -> None:
    """TD3 (policy_delay=2): the critic moves every update, the actor and targets every second."""
    assert agent.policy_delay == 2
    for n in range(1, updates + 1):
        before = _snapshot(agent)
        out = agent.update(make_batch())
        moved = {name: _moved(value, _snapshot(agent)[name]) for name, value in before.items()}
        actor_update = n % 2 == 0
        assert moved == {
            "critic": True,
            "actor": actor_update,
            "target_actor": actor_update,
            "target_critic": actor_update,
        }, n
        assert ("loss_actor" in out.keys()) is actor_update
        assert "loss_qvalue" in out.keys()


def test_each_step_that_compile_wraps_takes_only_the_batch(monkeypatch):
    import tensordict.nn

    compiled, captured = [], []
    monkeypatch.setattr(torch, "compile", lambda fn, **kwargs: compiled.append(fn) or fn)
    graph_module = tensordict.nn.CudaGraphModule

    def capture(fn, **kwargs):
        captured.append(fn)
        return graph_module(fn, **kwargs)

    monkeypatch.setattr(tensordict.nn, "CudaGraphModule", capture)
    agent = make("td3")
    with warnings.catch_warnings():
        # CudaGraphModule without CUDA warns and calls the function as it is.
        warnings.filterwarnings("ignore", "This module is instantiated on a machine without CUDA")
        agent.compile(cudagraphs=True)
    # Compiled: each step's loss terms; captured as a CUDA graph: each whole step.
    assert compiled == [agent._critic_terms, agent._actor_terms]
    assert captured == [agent.critic_step, agent.actor_step]
    for step in compiled + captured:
        parameters = list(inspect.signature(step).parameters.values())
        assert [p.name for p in parameters] == ["batch"]
        assert parameters[0].annotation != "bool" and parameters[0].default is inspect._empty
    # Through the CudaGraphModule wrappers (pass-through on a CPU), with the mark-step calls.
    assert_td3_cadence(agent)


def test_sacs_target_entropy_exists_before_the_first_update():
    # TorchRL's SACLoss makes this buffer on first access; made in the first compiled actor step,
    # it changed the loss under Dynamo and the actor's terms were traced again (the compiled
    # app runs in test_train_app count the traces).
    assert "_target_entropy" in dict(make("sac").loss.named_buffers())


# Compiled, the same cadence is checked by benchmarks/td3_cudagraph_check.py, which the dry run
# of benchmarks/gpu_check.sh runs on the CPU (tests/test_gpu_check.py::test_gpu_check_dry_run).
def test_td3_updates_actor_and_targets_every_second_update_eager():
    assert_td3_cadence(make("td3"))


@pytest.mark.parametrize("name", names())
def test_the_actor_moves_on_every_policy_delay_th_update(name):
    agent = make(name)
    for n in range(1, 2 * agent.policy_delay + 1):
        actor, critic = agent.loss.actor_network_params.clone(), agent.critic_params.clone()
        out = agent.update(make_batch())
        actor_update = n % agent.policy_delay == 0
        assert _moved(critic, agent.critic_params)
        assert _moved(actor, agent.loss.actor_network_params) is actor_update, n
        assert ("loss_actor" in out.keys()) is actor_update
        assert agent.loss_keys["critic"] in out.keys()


@pytest.mark.parametrize("name", names())
def test_every_critic_learns_on_squared_error_unless_algo_loss_function_says_otherwise(name):
    # TorchRL's TD3Loss and SACLoss default to smooth_l1 (Huber); the app's critics all use the
    # papers' squared error. The key reaches TorchRL's loss and changes the critic's loss.
    def critic_loss(loss_function: str | None) -> float:
        cfg = structured_config(OmegaConf.create({"algo": {"name": name}}))
        cfg.network.hidden_sizes = [16]
        if loss_function is not None:
            cfg.algo.loss_function = loss_function
        torch.manual_seed(0)
        agent = make_agent(cfg, N_OBS, SPEC, torch.device("cpu"))
        assert agent.loss.loss_function == (loss_function or "l2")
        torch.manual_seed(1)
        batch = make_batch(reward_scale=100.0)  # TD errors far above Huber's kink at 1
        return float(agent.update(batch)[agent.loss_keys["critic"]])

    squared, huber = critic_loss(None), critic_loss("smooth_l1")
    assert squared > 10 * huber  # squared error grows with the TD error's square, Huber linearly
    assert critic_loss("l2") == squared


@pytest.mark.parametrize("name", names())
def test_the_same_seed_gives_the_same_parameters(name):
    def run() -> dict:
        torch.manual_seed(0)
        agent = make(name)
        for _ in range(3):
            agent.update(make_batch())
        return agent.state_dict()

    first, second = run(), run()
    for key, value in first["loss"].items():
        assert torch.equal(value, second["loss"][key]), key


def test_the_mean_of_td3_updates_averages_actor_terms_over_actor_updates():
    torch.manual_seed(0)
    agent = make("td3")
    outs = [agent.update(make_batch()) for _ in range(3)]  # critic, both, critic
    mean = mean_over_updates(outs)
    assert torch.equal(mean["loss_actor"], outs[1]["loss_actor"])
    assert torch.equal(
        mean["loss_qvalue"], torch.stack([out["loss_qvalue"] for out in outs]).mean()
    )
    # A batch of critic-only updates has no actor terms, rather than a made-up value.
    assert "loss_actor" not in mean_over_updates([outs[0], outs[2]]).keys()


def test_the_mean_of_updates_with_the_same_terms_is_the_mean_of_their_stack():
    torch.manual_seed(0)
    agent = make("ddpg")
    outs = [agent.update(make_batch()) for _ in range(3)]
    mean, stacked = mean_over_updates(outs), torch.stack(outs).mean()
    assert set(mean.keys()) == set(stacked.keys())
    for key, value in stacked.items():
        assert torch.equal(mean[key], value), key


def _record_clipped_norms(agent: Agent) -> dict[str, list[float]]:
    """The total gradient norm each optimiser sees when it steps (after any clipping)."""
    norms: dict[str, list[float]] = {"actor": [], "critic": []}

    def hook(name):
        def record(optimizer, args, kwargs):
            grads = [
                p.grad for g in optimizer.param_groups for p in g["params"] if p.grad is not None
            ]
            norms[name].append(
                float(torch.linalg.vector_norm(torch.stack([g.norm() for g in grads])))
            )

        return record

    for name in norms:
        agent.optimizers[name].register_step_pre_hook(hook(name))
    return norms


@pytest.mark.parametrize("name", names())
def test_max_grad_norm_clips_each_network_before_its_step(name):
    max_norm = 1e-4
    torch.manual_seed(0)
    agent = make(name, max_grad_norm=max_norm)
    norms = _record_clipped_norms(agent)
    pre_clip = {"actor": [], "critic": []}
    for _ in range(2 * agent.policy_delay):
        out = agent.update(make_batch(reward_scale=100.0))  # large critic errors, large grads
        for network in pre_clip:
            if f"grad_norm_{network}" in out.keys():
                pre_clip[network].append(float(out[f"grad_norm_{network}"]))
    assert len(norms["critic"]) == 2 * agent.policy_delay and len(norms["actor"]) == 2
    for network, clipped in norms.items():
        assert len(pre_clip[network]) == len(clipped)
        assert all(norm > max_norm for norm in pre_clip[network]), (network, pre_clip)
        assert all(norm <= max_norm * (1 + 1e-4) for norm in clipped), (network, clipped)


@pytest.mark.parametrize("name", ["ddpg", "cdpp"])
def test_the_actor_step_uses_the_updated_critic(name):
    # The paper's order (Algorithm 3): the critic steps first, and the actor's gradient is that
    # of the updated critic: loss_actor is -Psi_new(s, mu_old(s)), not -Psi_old(s, mu_old(s)).
    torch.manual_seed(0)
    agent = make(name)
    loss, batch = agent.loss, make_batch(reward_scale=10.0)
    actor_before, critic_before = loss.actor_network_params.clone(), agent.critic_params.clone()

    def psi_of_actor(critic_params) -> torch.Tensor:
        td = batch.select("observation").clone()
        with torch.no_grad(), actor_before.to_module(loss.actor_network):
            td = loss.actor_network(td)
        with torch.no_grad(), critic_params.to_module(loss.value_network):
            return -loss.value_network(td)["state_action_value"].mean()

    out = agent.update(batch.clone())
    assert _moved(critic_before, agent.critic_params)
    new, old = psi_of_actor(agent.critic_params), psi_of_actor(critic_before)
    torch.testing.assert_close(out["loss_actor"], new)
    assert not torch.allclose(out["loss_actor"], old)


def test_cdpp_without_noise_updates_as_the_control_does():
    # The ablation's gate: with noise_std=0 every Monte Carlo set is its centre, so CDPP's target
    # is DDPG's and the alpha term is 0; CDPP's update through the app is then the control's
    # (DDPG with CDPP's learning rates and tau) on the same networks and batches.
    def build(name: str, **algo) -> Agent:
        cfg = structured_config(OmegaConf.create({"algo": {"name": name, **algo}}))
        cfg.network.hidden_sizes = [16]
        torch.manual_seed(7)
        return make_agent(cfg, N_OBS, SPEC, torch.device("cpu"))

    cdpp = build("cdpp", noise_std=0.0, eta=0.05, beta=1.0)
    control = build("ddpg", tau=5e-3, actor_lr=5e-5, critic_lr=5e-4)
    for a, b in zip(
        cdpp.critic_params.values(True, True), control.critic_params.values(True, True), strict=True
    ):
        assert torch.equal(a, b)  # the same networks to start from
    for _ in range(5):
        batch = make_batch()
        out_c, out_d = cdpp.update(batch.clone()), control.update(batch.clone())
        torch.testing.assert_close(out_c["target_value"], out_d["target_value"].mean())
        torch.testing.assert_close(out_c["loss_value"], out_d["loss_value"])
        assert float(out_c["kl_term"].abs()) < 1e-6
    pairs = [
        (cdpp.critic_params, control.critic_params),
        (cdpp.loss.actor_network_params, control.loss.actor_network_params),
        (cdpp.loss.target_value_network_params, control.loss.target_value_network_params),
    ]
    for mine, theirs in pairs:
        for a, b in zip(mine.values(True, True), theirs.values(True, True), strict=True):
            torch.testing.assert_close(a, b)


# aot_eager (Dynamo and AOTAutograd: what depends on the TorchRL release) in the fast tier, which
# CI runs on both releases; Inductor, whose compiled terms draw eager's random numbers only with
# fallback_random (dropping compile_with_eager_random makes it fail), in the full suite.
@pytest.mark.parametrize("backend", ["aot_eager", pytest.param("inductor", marks=pytest.mark.slow)])
def test_a_compiled_cdpp_agent_updates_as_the_eager_one(backend):
    # compile() compiles each step's loss terms; backward, Adam, the targets and beta="auto"
    # stay eager. From the same seed the two agents take the same steps, up to float rounding.
    import torch._inductor.config as inductor_config

    # compile() sets fallback_random process-wide: put it back after the test (config.patch:
    # monkeypatch's undo would delete the option). The FX graph cache on, whatever the
    # environment says: its counters show whether Inductor generated code.
    patch = {"fallback_random": inductor_config.fallback_random, "fx_graph_cache": True}
    with inductor_config.patch(force_disable_caches=False, **patch):
        _compare_compiled_and_eager_cdpp_agents(backend)


def test_compile_backend_reaches_the_update_and_the_collecting_policy(tmp_path, monkeypatch):
    # The app's run set-up passes compile_backend to Agent.compile and to TorchRL's collector.
    from torchrl_cdpp.app.trainer import start

    backends = []
    real_compile = Agent.compile
    monkeypatch.setattr(
        Agent, "compile", lambda self, **kw: backends.append(kw) or real_compile(self, **kw)
    )
    cfg = structured_config(
        OmegaConf.create(
            {
                "algo": {"name": "ddpg"},
                "env": {"name": "Pendulum-v1"},
                "compile": True,
                "compile_backend": "eager",
                "collector": {"total_frames": 400, "init_random_frames": 200},
                "network": {"hidden_sizes": [8]},
            }
        )
    )
    trainer = start(cfg, tmp_path)  # Dynamo traces on the first call: none here
    try:
        assert backends == [{"cudagraphs": False, "backend": "eager"}]
        assert trainer.collector.compiled_policy_kwargs == {"backend": "eager"}
    finally:
        trainer.close()


def _inductor_graphs() -> int:
    """Graphs Inductor has generated code for (or taken from its cache) in this process."""
    counters = torch._dynamo.utils.counters["inductor"]
    return sum(counters[f"fxgraph_cache_{event}"] for event in ("miss", "hit", "bypass"))


def _compare_compiled_and_eager_cdpp_agents(backend: str):
    counters = torch._dynamo.utils.counters
    batches = [make_batch() for _ in range(3)]
    agents = []
    for compiled in (False, True):
        torch.manual_seed(0)
        agent = make("cdpp")
        if compiled:
            torch._dynamo.reset()
            agent.compile(backend=backend)
        frames = counters["frames"]["ok"]
        inductor_graphs = _inductor_graphs()
        outs = [agent.update(batch.clone()) for batch in batches]
        # Compiled: Dynamo compiled both steps' terms (no silent fallback to eager), and only
        # Inductor, the default backend, generated code for them.
        assert counters["frames"]["ok"] - frames >= (2 if compiled else 0)
        inductor_graphs = _inductor_graphs() - inductor_graphs
        assert (inductor_graphs > 0) == (compiled and backend == "inductor"), inductor_graphs
        agents.append((agent, outs))
    (eager, eager_outs), (comp, comp_outs) = agents
    for a, b in zip(eager_outs, comp_outs, strict=True):
        assert set(a.keys()) == set(b.keys())
        for key in a.keys():
            torch.testing.assert_close(a[key], b[key], rtol=1e-4, atol=1e-5, msg=key)
    # Every network, online and target, and the temperatures' state.
    torch.testing.assert_close(
        eager.loss.state_dict(), comp.loss.state_dict(), rtol=1e-5, atol=1e-6
    )
    beta = [agent.exploration_policy[-1].current_beta() for agent in (eager, comp)]
    assert beta[0] == pytest.approx(float(beta[1]), rel=1e-5)


def _capturable(agent: Agent) -> list[bool]:
    return [g["capturable"] for optim in agent.optimizers.values() for g in optim.param_groups]


def test_cuda_graph_runs_make_adam_capturable_and_checkpoints_do_not_carry_it():
    from torchrl_cdpp.app.agents import _set_capturable

    # SAC: a fused Adam per network and a plain one for the temperature.
    agent = make("sac")
    agent.update(make_batch())  # the optimisers now have state (their step counters)
    _set_capturable(agent.optimizers, True)  # as compile(cudagraphs=True) does on a GPU
    assert _capturable(agent) and all(_capturable(agent))
    steps = [s["step"] for optim in agent.optimizers.values() for s in optim.state.values()]
    assert steps and all(step.dtype == torch.float32 for step in steps)
    # A checkpoint of that run, resumed: compile() decides, and on a CPU Adam can step again.
    other = make("sac")
    other.load_state_dict(agent.state_dict())
    assert not any(_capturable(other))
    other.update(make_batch())
    # The CPU pass-through of compile(cudagraphs=True) leaves the optimisers as they are.
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "This module is instantiated on a machine without CUDA")
        other.compile(cudagraphs=True)
    assert not any(_capturable(other))
