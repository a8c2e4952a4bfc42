"""Agents of the training app: networks, loss, exploration policy, optimisers and the update.

One small builder per algorithm says how to make its loss and its exploration policy; the
networks, the optimisers and the update step are shared (BenchMARL's layout). Adding an
algorithm is a builder, a config dataclass and a YAML file.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import (
    NormalParamExtractor,
    TensorDictModule,
    TensorDictModuleBase,
    TensorDictSequential,
)
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import (
    MLP,
    Actor,
    AdditiveGaussianModule,
    ProbabilisticActor,
    TanhModule,
    TanhNormal,
    ValueOperator,
)
from torchrl.objectives import DDPGLoss, LossModule, SACLoss, SoftUpdate, TD3Loss

from torchrl_cdpp import BoltzmannSamplingActor, CDPPLoss
from torchrl_cdpp.app.config import resolve_cdpp_temperatures
from torchrl_cdpp.app.devices import compile_with_eager_random, resolve_mc_dtype
from torchrl_cdpp.temperature import AutoTemperature

__all__ = [
    "ALGORITHMS",
    "Agent",
    "AlgorithmSpec",
    "make_actor",
    "make_agent",
    "make_critic",
    "make_stochastic_actor",
]

_ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}


def make_actor(
    n_obs: int, action_spec: Bounded, hidden_sizes: list[int], activation: str = "relu"
) -> TensorDictSequential:
    """The deterministic actor mu: an MLP whose tanh output is scaled to the action bounds."""
    n_act = action_spec.shape[-1]
    mlp = MLP(
        in_features=n_obs,
        out_features=n_act,
        num_cells=list(hidden_sizes),
        activation_class=_ACTIVATIONS[activation],
    )
    return TensorDictSequential(
        Actor(mlp, in_keys=["observation"], out_keys=["param"]),
        TanhModule(in_keys=["param"], out_keys=["action"], spec=action_spec),
    )


def make_critic(
    n_obs: int, n_act: int, hidden_sizes: list[int], activation: str = "relu"
) -> ValueOperator:
    """The critic Psi(s, a) (a Q-network for DDPG): an MLP on the concatenated state and action."""
    mlp = MLP(
        in_features=n_obs + n_act,
        out_features=1,
        num_cells=list(hidden_sizes),
        activation_class=_ACTIVATIONS[activation],
    )
    return ValueOperator(mlp, in_keys=["observation", "action"])


def _cdpp_loss(algo, actor, critic, action_spec) -> LossModule:
    # The target's critic runs on the learner's device, where the critic's parameters are; the
    # exploration policy (BoltzmannSamplingActor.from_loss) stays in float32 whatever this is.
    device = next(critic.parameters()).device
    mc_dtype = resolve_mc_dtype(algo.mc_dtype, device, log=True)
    loss = CDPPLoss(
        actor,
        critic,
        action_spec=action_spec,
        eta=algo.eta,
        eta_target_entropy=algo.eta_target_entropy,
        num_samples=algo.num_samples,
        noise_std=algo.noise_std,
        alpha=algo.alpha,
        operator=algo.operator,
        mc_dtype=mc_dtype,
    )
    loss.make_value_estimator(gamma=algo.gamma)
    return loss


def _cdpp_policy(algo, loss, actor, action_spec) -> TensorDictModuleBase:
    # Algorithm 2: Boltzmann sampling around the target actor, scored by the target critic.
    return BoltzmannSamplingActor.from_loss(
        loss,
        use_target=algo.policy_use_target,
        num_samples=algo.policy_num_samples,
        noise_std=algo.policy_noise_std,
        beta=algo.beta,
        beta_target_entropy=algo.beta_target_entropy,
    )


def _ddpg_loss(algo, actor, critic, action_spec) -> LossModule:
    # The paper's DDPG baseline keeps target copies of both networks.
    loss = DDPGLoss(actor, critic, delay_actor=True, delay_value=True)
    loss.make_value_estimator(gamma=algo.gamma)
    return loss


def _ddpg_policy(algo, loss, actor, action_spec) -> TensorDictModuleBase:
    noise = AdditiveGaussianModule(
        spec=action_spec,
        sigma_init=float(algo.exploration_noise_std),
        sigma_end=float(algo.exploration_noise_std),
        annealing_num_steps=1,
    )
    return TensorDictSequential(actor, noise)


def _td3_loss(algo, actor, critic, action_spec) -> LossModule:
    loss = TD3Loss(
        actor,
        critic,
        action_spec=action_spec,
        num_qvalue_nets=2,
        policy_noise=algo.policy_noise,
        noise_clip=algo.noise_clip,
    )
    loss.make_value_estimator(gamma=algo.gamma)
    return loss


def make_stochastic_actor(
    n_obs: int, action_spec: Bounded, hidden_sizes: list[int], activation: str = "relu"
) -> ProbabilisticActor:
    """SAC's actor: a tanh-squashed Gaussian within the action bounds; its mode at evaluation."""
    n_act = action_spec.shape[-1]
    mlp = MLP(
        in_features=n_obs,
        out_features=2 * n_act,
        num_cells=list(hidden_sizes),
        activation_class=_ACTIVATIONS[activation],
    )
    module = TensorDictModule(
        nn.Sequential(mlp, NormalParamExtractor()),
        in_keys=["observation"],
        out_keys=["loc", "scale"],
    )
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        return_log_prob=False,
    )


def _sac_loss(algo, actor, critic, action_spec) -> LossModule:
    loss = SACLoss(
        actor,
        critic,
        num_qvalue_nets=2,
        action_spec=action_spec,
        alpha_init=algo.alpha_init,
        target_entropy="auto",
    )
    loss.make_value_estimator(gamma=algo.gamma)
    return loss


def _own_policy(algo, loss, actor, action_spec) -> TensorDictModuleBase:
    # SAC explores by sampling its own stochastic actor (ExplorationType.RANDOM).
    return actor


# -- loss terms of the split update ----------------------------------------------------------
# Each pair replaces one ``loss(batch)`` call by its two halves, with the losses' own per-term
# methods: the critic's terms (which write the batch's ``td_error``, as ``forward`` does) and
# the actor's. They return plain dicts of tensors; the Agent detaches them.


def _value_terms(loss, batch: TensorDictBase) -> dict[str, torch.Tensor]:
    """DDPGLoss: ``loss_value`` and its diagnostics, as ``DDPGLoss.forward`` returns them."""
    loss_value, metadata = loss.loss_value(batch)
    return {"loss_value": loss_value, **metadata}


def _cdpp_value_terms(loss, batch: TensorDictBase) -> dict[str, torch.Tensor]:
    """CDPPLoss: as DDPG, after ``forward``'s check that the batch has every entry it reads."""
    loss._check_in_keys(batch)
    return _value_terms(loss, batch)


def _actor_terms(loss, batch: TensorDictBase) -> dict[str, torch.Tensor]:
    """DDPGLoss / CDPPLoss: ``-Psi(s, mu(s))`` with the critic detached."""
    loss_actor, metadata = loss.loss_actor(batch)
    return {"loss_actor": loss_actor, **metadata}


def _td3_value_terms(loss, batch: TensorDictBase) -> dict[str, torch.Tensor]:
    """TD3Loss.value_loss; the priority is the larger Q-network's squared error, as forward's."""
    loss_qvalue, metadata = loss.value_loss(batch)
    batch.set(loss.tensor_keys.priority, metadata.pop("td_error").detach().max(0)[0])
    return {"loss_qvalue": loss_qvalue, **metadata}


def _td3_actor_terms(loss, batch: TensorDictBase) -> dict[str, torch.Tensor]:
    """TD3Loss.actor_loss: ``-Q_1(s, mu(s))`` with the Q-networks detached."""
    loss_actor, metadata = loss.actor_loss(batch)
    return {"loss_actor": loss_actor, **metadata}


# What SACLoss.forward clears for torch.compile after its terms (TensorDict weak references).
_SAC_PARAMS = (
    "actor_network_params",
    "qvalue_network_params",
    "target_actor_network_params",
    "target_qvalue_network_params",
)


def _sac_value_terms(loss, batch: TensorDictBase) -> dict[str, torch.Tensor]:
    """SACLoss (version 2: no state-value network, the app's) Q-loss; forward's ``td_error``."""
    loss_qvalue, metadata = loss.qvalue_v2_loss(batch)
    batch.set(loss.tensor_keys.priority, metadata["td_error"])
    loss._clear_weakrefs(batch, *_SAC_PARAMS)
    return {"loss_qvalue": loss_qvalue}


def _sac_actor_terms(loss, batch: TensorDictBase) -> dict[str, torch.Tensor]:
    """SAC's actor and temperature losses, reduced and reported as ``SACLoss.forward`` does."""
    loss_actor, metadata = loss.actor_loss(batch)
    log_prob = metadata["log_prob"]
    weights = loss._maybe_get_priority_weight(batch)
    loss_alpha = loss._reduce_loss(loss.alpha_loss(log_prob), tensordict=batch, weights=weights)
    loss._clear_weakrefs(batch, *_SAC_PARAMS)
    return {
        "loss_actor": loss_actor,
        "loss_alpha": loss_alpha,
        "alpha": loss._alpha,
        "entropy": -log_prob.mean(),
    }


@dataclass(frozen=True)
class AlgorithmSpec:
    """How an algorithm builds its networks, loss and exploration policy, and what it optimises."""

    make_loss: Callable  # (algo_cfg, actor, critic, action_spec) -> LossModule
    make_policy: Callable  # (algo_cfg, loss, actor, action_spec) -> exploration policy
    make_actor: Callable = make_actor  # (n_obs, action_spec, hidden_sizes, activation)
    # The split update's halves, (loss, batch) -> {name: tensor}: the critic's terms (its loss
    # under critic_loss_key, the diagnostics) and the actor's (loss_actor; SAC: loss_alpha).
    critic_terms: Callable = _value_terms
    actor_terms: Callable = _actor_terms
    critic_loss_key: str = "loss_value"
    critic_params: str = "value_network_params"  # the loss's attribute holding the critic


#: The algorithms of the app, by ``algo.name``.
ALGORITHMS: dict[str, AlgorithmSpec] = {
    "cdpp": AlgorithmSpec(_cdpp_loss, _cdpp_policy, critic_terms=_cdpp_value_terms),
    "cdpp_b": AlgorithmSpec(_cdpp_loss, _cdpp_policy, critic_terms=_cdpp_value_terms),
    "ddpg": AlgorithmSpec(_ddpg_loss, _ddpg_policy),
    "td3": AlgorithmSpec(
        _td3_loss,
        _ddpg_policy,
        critic_terms=_td3_value_terms,
        actor_terms=_td3_actor_terms,
        critic_loss_key="loss_qvalue",
        critic_params="qvalue_network_params",
    ),
    "sac": AlgorithmSpec(
        _sac_loss,
        _own_policy,
        make_actor=make_stochastic_actor,
        critic_terms=_sac_value_terms,
        actor_terms=_sac_actor_terms,
        critic_loss_key="loss_qvalue",
        critic_params="qvalue_network_params",
    ),
}


@dataclass
class Agent:
    """Everything that learns: the loss (networks and targets), optimisers and target updater.

    ``optimizers`` maps ``"actor"``, ``"critic"`` and, for SAC, ``"alpha"`` to Adam optimisers;
    ``loss_keys`` maps the same names to the loss terms they minimise. ``critic_terms`` and
    ``actor_terms`` compute the two halves of the loss (:class:`AlgorithmSpec`).

    An update is two steps, in the paper's order (Algorithm 3: the critic, then the actor with
    the gradient of the updated critic, then the targets), Fujimoto's TD3 and LeanRL's:
    :meth:`critic_step` on every update, :meth:`actor_step` (actor, SAC's temperature, targets,
    and ``beta="auto"``) on every ``policy_delay``-th one (TD3: 2; the others: 1). Each step
    takes only the batch, so each can be compiled and captured as its own CUDA graph: a graph
    replays the branch it was captured with, so one graph of an update with an ``update_actor``
    flag would never move the actor again after a capture on a critic-only update.
    """

    loss: LossModule
    updater: SoftUpdate
    exploration_policy: TensorDictModuleBase
    eval_policy: TensorDictModuleBase
    optimizers: dict[str, torch.optim.Optimizer]
    loss_keys: dict[str, str]
    critic_params: TensorDictBase
    critic_terms: Callable[[LossModule, TensorDictBase], dict]
    actor_terms: Callable[[LossModule, TensorDictBase], dict]
    policy_delay: int = 1
    max_grad_norm: float | None = None

    def __post_init__(self) -> None:
        self._critic_update = self.critic_step
        self._actor_update = self.actor_step
        self._cudagraphs = False
        self._num_updates = 0
        # beta="auto" adapts in the update, on replay states (BoltzmannSamplingActor).
        policy = self.exploration_policy
        self._adapts_beta = (
            isinstance(policy, BoltzmannSamplingActor) and policy[-1].beta_tuner is not None
        )

    def compile(self, *, cudagraphs: bool = False) -> None:
        """Compiles each step of the update (loss term, backward, Adam, targets), as LeanRL.

        With ``cudagraphs``, each compiled step is also captured as a CUDA graph
        (tensordict's ``CudaGraphModule``, after 4 warm-up calls of that step).

        On a CPU learner this also sets Inductor's ``fallback_random`` (process-wide): compiled
        code then draws its random numbers with eager's generator. Inductor's own CPU normals
        cost about 2 ms per CDPP update at batch 64 (the 2 x 64 x 30 x 6 Monte Carlo noise;
        eager's ``torch.randn``: 0.09 ms, docs/PERFORMANCE.md), and the compiled update then
        draws the same noise as the eager one.
        """
        device = next(self.loss.parameters()).device
        if device.type == "cpu":
            compile_with_eager_random()
        self._critic_update = _compiled(self.critic_step, cudagraphs, device)
        self._actor_update = _compiled(self.actor_step, cudagraphs, device)
        self._cudagraphs = cudagraphs

    def critic_step(self, batch: TensorDictBase) -> TensorDict:
        """One step of the critic on its own loss; the critic's terms and diagnostics, detached.

        Also writes the batch's ``td_error`` (the losses' priority), as the losses' forward does.
        """
        out = self.critic_terms(self.loss, batch)
        out[self.loss_keys["critic"]].backward()
        self._clip_grads("critic", self.critic_params, out)
        self._step(["critic"])
        return TensorDict(out, []).detach()

    def actor_step(self, batch: TensorDictBase) -> TensorDict:
        """One step of the actor (and SAC's temperature), then the targets and ``beta="auto"``.

        beta is adapted here, not in :meth:`critic_step`: it scores the exploring networks (the
        targets by default), which move only in this step. Only CDPP adapts beta, and its
        ``policy_delay`` is 1, so this is every update.
        """
        out = self.actor_terms(self.loss, batch)
        names = [name for name in self.optimizers if name != "critic"]
        # The actor's and the temperature's losses reach disjoint parameters: one backward.
        sum(out[self.loss_keys[name]] for name in names).backward()
        self._clip_grads("actor", self.loss.actor_network_params, out)
        self._step(names)
        self.updater.step()
        if self._adapts_beta:
            self.exploration_policy.adapt_temperature(batch)
        return TensorDict(out, []).detach()

    def _clip_grads(self, name: str, params: TensorDictBase, out: dict) -> None:
        # Reports the norm before clipping as grad_norm_<name> (clip_grad_norm_'s return value).
        if self.max_grad_norm is not None:
            grads = list(params.values(True, True))
            out[f"grad_norm_{name}"] = nn.utils.clip_grad_norm_(grads, self.max_grad_norm)

    def _step(self, names: list[str]) -> None:
        for name in names:
            self.optimizers[name].step()
            self.optimizers[name].zero_grad(set_to_none=True)

    def update(self, batch: TensorDictBase) -> TensorDict:
        """One update: the critic step, then every ``policy_delay`` updates the actor step.

        Returns the critic's outputs, and the actor's when its step ran (on TD3's critic-only
        updates there is no ``loss_actor``; the trainer averages each term over the updates
        that returned it).
        """
        self._num_updates += 1
        actor_step = self._num_updates % self.policy_delay == 0
        # The actor step gets the batch as sampled: the critic step writes ``td_error`` into
        # its input, except on a CUDA-graph replay, and a key that comes and goes would make
        # the compiled actor step recompile, or its graph copy its inputs key by key.
        actor_batch = batch.copy() if actor_step else None
        out = self._run(self._critic_update, batch)
        if actor_step:
            out.update(self._run(self._actor_update, actor_batch))
        return out

    def _run(self, step: Callable, batch: TensorDictBase) -> TensorDict:
        # Tells torch's CUDA-graph bookkeeping that a new iteration begins, before each call of
        # a captured step, as TorchRL's sota scripts do before each captured update.
        if self._cudagraphs:
            torch.compiler.cudagraph_mark_step_begin()
        return step(batch)

    @property
    def sampling_entropy_key(self):
        """Where the exploration policy writes its sampling entropy (None if it does not)."""
        policy = self.exploration_policy
        return policy[-1].entropy_key if isinstance(policy, BoltzmannSamplingActor) else None

    def current_beta(self) -> torch.Tensor | float | None:
        """The Boltzmann policy's inverse temperature (None for other exploration policies)."""
        policy = self.exploration_policy
        if not isinstance(policy, BoltzmannSamplingActor):
            return None
        return policy[-1].current_beta()

    @torch.no_grad()
    def predict_value(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The online critic's Psi(s, a) (first Q-network for TD3 / SAC) on given state-actions."""
        td = tensordict.select("observation", "action").clone(False)
        if hasattr(self.loss, "qvalue_network"):
            with self.critic_params[0].to_module(self.loss.qvalue_network):
                return self.loss.qvalue_network(td)["state_action_value"].squeeze(-1)
        return self.loss.value_network(td)["state_action_value"].squeeze(-1)

    def _policy_temperatures(self) -> dict[str, AutoTemperature]:
        # The exploration policy's own state (beta="auto"); its networks are the loss's.
        return {
            name: module
            for name, module in self.exploration_policy.named_modules()
            if isinstance(module, AutoTemperature)
        }

    def state_dict(self) -> dict:
        return {
            "loss": self.loss.state_dict(),
            "optimizers": {name: optim.state_dict() for name, optim in self.optimizers.items()},
            "num_updates": self._num_updates,
            "policy_temperatures": {
                name: module.state_dict() for name, module in self._policy_temperatures().items()
            },
        }

    def load_state_dict(self, state: dict) -> None:
        """Loads :meth:`state_dict`; entries an older version did not save keep their defaults."""
        self.loss.load_state_dict(state["loss"])
        for name, optim in self.optimizers.items():
            optim.load_state_dict(state["optimizers"][name])
        self._num_updates = int(state.get("num_updates", 0))
        saved = state.get("policy_temperatures", {})
        for name, module in self._policy_temperatures().items():
            if name in saved:
                module.load_state_dict(saved[name])


def _compiled(step: Callable, cudagraphs: bool, device: torch.device) -> Callable:
    """``torch.compile(step)``, captured as a CUDA graph on ``device`` with ``cudagraphs``."""
    step = torch.compile(step)
    if cudagraphs:
        from tensordict.nn import CudaGraphModule

        # in_keys=[]: the step takes a whole TensorDict (the batch) and returns one. device:
        # the capture stream must be the learner's GPU's, not the current CUDA device's.
        step = CudaGraphModule(step, in_keys=[], out_keys=[], warmup=5, device=device)
    return step


def make_agent(cfg, n_obs: int, action_spec: Bounded, device: torch.device) -> Agent:
    """Builds the agent named by ``cfg.algo.name`` for a task's observation size and actions."""
    resolve_cdpp_temperatures(cfg)  # a no-op for a config from prepare_run or a checkpoint
    algo, net = cfg.algo, cfg.network
    spec = ALGORITHMS[algo.name]
    action_spec = action_spec.to(device)
    actor = spec.make_actor(n_obs, action_spec, net.hidden_sizes, net.activation).to(device)
    critic = make_critic(n_obs, action_spec.shape[-1], net.hidden_sizes, net.activation)
    critic = critic.to(device)
    loss = spec.make_loss(algo, actor, critic, action_spec)
    # The updater first: a loss warns when its target parameters are read without one.
    updater = SoftUpdate(loss, tau=algo.tau)
    policy = spec.make_policy(algo, loss, actor, action_spec)
    critic_params = getattr(loss, spec.critic_params)
    # fused=True: one kernel for the whole parameter list instead of a loop of small ops.
    optimizers = {
        "actor": torch.optim.Adam(
            loss.actor_network_params.values(True, True), lr=algo.actor_lr, fused=True
        ),
        "critic": torch.optim.Adam(critic_params.values(True, True), lr=algo.critic_lr, fused=True),
    }
    loss_keys = {"actor": "loss_actor", "critic": spec.critic_loss_key}
    if algo.name == "sac":
        optimizers["alpha"] = torch.optim.Adam([loss.log_alpha], lr=algo.alpha_lr)
        loss_keys["alpha"] = "loss_alpha"
    return Agent(
        loss=loss,
        updater=updater,
        exploration_policy=policy,
        eval_policy=actor,
        optimizers=optimizers,
        loss_keys=loss_keys,
        critic_params=critic_params,
        critic_terms=spec.critic_terms,
        actor_terms=spec.actor_terms,
        policy_delay=int(getattr(algo, "policy_delay", 1)),
        max_grad_norm=cfg.optim.max_grad_norm,
    )
