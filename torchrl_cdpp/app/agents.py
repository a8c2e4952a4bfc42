"""The agent of the training app: the loss, exploration policy, optimisers and the update.

What differs between algorithms lives in each algorithm's object (:mod:`torchrl_cdpp.app.algorithms`,
one module each: its config schema, loss, exploration policy, parameter groups, policy delay,
value predictor and the two halves of its loss); the networks (:mod:`torchrl_cdpp.app.networks`),
the optimisers and the two-step update here are shared (BenchMARL's layout). :func:`make_agent`
looks ``cfg.algo.name`` up in the registry. Adding an algorithm is one module under
``torchrl_cdpp/app/algorithms/`` (a config dataclass and an
:class:`~torchrl_cdpp.app.algorithms.Algorithm` subclass, registered) and one
``conf/algo/<name>.yaml``; nothing here changes (``tests/app/test_registry.py`` adds one).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.data import Bounded
from torchrl.objectives import LossModule, SoftUpdate

from torchrl_cdpp.app.algorithms import Algorithm, get_algorithm
from torchrl_cdpp.app.devices import COMPILE_BACKENDS, compile_with_eager_random

__all__ = ["Agent", "make_agent", "mean_over_updates"]


@dataclass
class Agent:
    """Everything that learns: the loss (networks and targets), optimisers and target updater.

    ``optimizers`` maps the algorithm's parameter groups (``"actor"``, ``"critic"`` and any
    other, such as a temperature: :meth:`Algorithm.param_groups`) to Adam optimisers;
    ``loss_keys`` maps the same names to the loss terms they minimise. ``algorithm`` computes
    the two halves of the loss, the online critic's value and what runs after the actor step.

    An update is two steps, in the paper's order (Algorithm 3: the critic, then the actor with
    the gradient of the updated critic, then the targets), Fujimoto's TD3 and LeanRL's:
    :meth:`critic_step` on every update, :meth:`actor_step` (the actor and every other group,
    the targets, then :meth:`Algorithm.after_actor_step`) on every ``policy_delay``-th one
    (TD3: 2; the others: 1). Each step
    takes only the batch, so each can be captured as its own CUDA graph: a graph
    replays the branch it was captured with, so one graph of an update with an ``update_actor``
    flag would never move the actor again after a capture on a critic-only update.
    """

    algorithm: Algorithm
    loss: LossModule
    updater: SoftUpdate
    exploration_policy: TensorDictModuleBase
    eval_policy: TensorDictModuleBase
    optimizers: dict[str, torch.optim.Optimizer]
    loss_keys: dict[str, str]
    critic_params: TensorDictBase
    policy_delay: int = 1
    max_grad_norm: float | None = None

    def __post_init__(self) -> None:
        # The loss terms of each step (compiled by :meth:`compile`) and the steps themselves.
        self._critic_forward = self._critic_terms
        self._actor_forward = self._actor_terms
        self._critic_update = self.critic_step
        self._actor_update = self.actor_step
        self._cudagraphs = False
        # The gradient updates made so far (a resumed run's include those before its stop).
        self.num_updates = 0

    def compile(self, *, cudagraphs: bool = False, backend: str = COMPILE_BACKENDS[0]) -> None:
        """Compiles the loss terms of each step (forward and, through AOTAutograd, backward).

        The rest of a step runs eagerly: ``backward()`` is a graph break for Dynamo and the
        fused Adam is never traced (torch disables tracing into it), so compiling the whole
        step bought no fused code for them and made Dynamo trace each step's loss twice (once
        to find the break, once to compile up to it), plus the optimiser's wrappers
        (docs/PERFORMANCE.md, section 7).

        With ``cudagraphs``, each whole step (compiled terms, backward, Adam, targets) is
        captured as a CUDA graph (tensordict's ``CudaGraphModule``, after 4 warm-up calls of
        that step).

        ``backend`` is ``torch.compile``'s, one of
        :data:`~torchrl_cdpp.app.devices.COMPILE_BACKENDS` (the app's ``compile_backend``):
        ``"aot_eager"`` or ``"eager"`` trace the same terms without generating code.

        With Inductor on a CPU learner this also sets its ``fallback_random`` (process-wide):
        compiled code then draws its random numbers with eager's generator. Inductor's own CPU
        normals cost about 2 ms per CDPP update at batch 64 (the 2 x 64 x 30 x 6 Monte Carlo
        noise; eager's ``torch.randn``: 0.09 ms, docs/PERFORMANCE.md), and the compiled update
        then draws the same noise as the eager one.
        """
        device = self.device
        if device.type == "cpu" and backend == "inductor":
            compile_with_eager_random()
        # Methods, not functools.partial: torch.compile runs a callable without source code
        # through one shared wrapper frame (as it does the collector's compiled policy), and
        # the terms would then share that frame's compiled entries and its recompile limit.
        self._critic_forward = torch.compile(self._critic_terms, backend=backend)
        self._actor_forward = torch.compile(self._actor_terms, backend=backend)
        if cudagraphs and device.type == "cuda":
            # Adam now steps eagerly inside the captured graph, where torch refuses a
            # non-capturable optimiser (Dynamo used to flip the flag while tracing its step).
            _set_capturable(self.optimizers, True)
        self._critic_update = _captured(self.critic_step, cudagraphs, device)
        self._actor_update = _captured(self.actor_step, cudagraphs, device)
        self._cudagraphs = cudagraphs

    def _critic_terms(self, batch: TensorDictBase) -> dict:
        return self.algorithm.critic_terms(self.loss, batch)

    def _actor_terms(self, batch: TensorDictBase) -> dict:
        return self.algorithm.actor_terms(self.loss, batch)

    def critic_step(self, batch: TensorDictBase) -> TensorDict:
        """One step of the critic on its own loss; the critic's terms and diagnostics, detached.

        Also writes the batch's ``td_error`` (the losses' priority), as the losses' forward does.
        """
        out = self._critic_forward(batch)
        self.critic_loss(out).backward()
        self._clip_grads("critic", self.critic_params, out)
        self._step(["critic"])
        return TensorDict(out, []).detach()

    def critic_loss(self, out: TensorDictBase | dict) -> torch.Tensor:
        """The critic's loss term in a step's outputs: the "critic" parameter group's.

        Each algorithm names it (``loss_value``; TD3's and SAC's ``loss_qvalue``), so shared
        code asks the agent rather than looking the name up.
        """
        return out[self.loss_keys["critic"]]

    def actor_step(self, batch: TensorDictBase) -> TensorDict:
        """One step of the actor (and every other group), the targets, then the algorithm's own
        :meth:`~Algorithm.after_actor_step` (CDPP adapts ``beta="auto"`` there)."""
        out = self._actor_forward(batch)
        names = [name for name in self.optimizers if name != "critic"]
        # The actor's and the other groups' losses reach disjoint parameters: one backward.
        sum(out[self.loss_keys[name]] for name in names).backward()
        self._clip_grads("actor", self.loss.actor_network_params, out)
        self._step(names)
        self.updater.step()
        self.algorithm.after_actor_step(self.exploration_policy, batch)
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
        self.num_updates += 1
        actor_step = self.num_updates % self.policy_delay == 0
        # The actor step gets the batch as sampled: the critic step writes ``td_error`` into
        # its input, except on a CUDA-graph replay, and a key that comes and goes would make
        # the compiled actor terms recompile, or its graph copy its inputs key by key.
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

    def metrics(self, means: TensorDictBase, value_scale: float) -> dict[str, torch.Tensor]:
        """What a batch's updates log (``train/<name>``), from their outputs' ``means``.

        The critic's loss as ``loss_value`` whatever the algorithm names it, the actor's (absent
        when no update of the batch stepped it), the critic's predictions and targets divided
        by ``value_scale`` (``env.reward_scale``: they compare with returns in the task's
        units), then the algorithm's own (:meth:`Algorithm.update_metrics`), in the critic's
        units, where its temperatures act on them.
        """
        out = {"loss_value": self.critic_loss(means)}
        if "loss_actor" in means.keys():
            out["loss_actor"] = means["loss_actor"]
        for key in ("pred_value", "target_value"):
            if key in means.keys():
                out[key] = means[key] / value_scale
        out.update(self.algorithm.update_metrics(means, self.exploration_policy))
        return out

    def explored(self, frames: int) -> None:
        """Advances the exploration module's annealing by ``frames``, if it anneals (TorchRL's
        exploration modules' ``step``)."""
        step = getattr(self.exploration_policy[-1], "step", None)
        if step is not None:
            step(frames)

    @property
    def device(self) -> torch.device:
        """Where the networks learn."""
        return next(self.loss.parameters()).device

    def without_policy_diagnostics(
        self, data: TensorDictBase
    ) -> tuple[TensorDictBase, dict[str, torch.Tensor]]:
        """``data`` without the exploration policy's diagnostic entries, and those entries.

        :meth:`Algorithm.policy_diagnostics` names them: they are logged, not replayed.
        """
        found = {}
        for name, key in self.algorithm.policy_diagnostics(self.exploration_policy).items():
            if key in data.keys(True):
                found[name] = data.get(key)
                data = data.exclude(key)
        return data, found

    def critic_value(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The online critic's Psi(s, a) (the first Q-network of several) on given state-actions.

        The one value every diagnostic reads; with gradients (the action landscape takes them),
        so callers that need none run it under ``torch.no_grad()``.
        """
        td = tensordict.select("observation", "action")
        return self.algorithm.predict_value(self.loss, td)

    def _policy_state(self) -> dict[str, nn.Module]:
        return self.algorithm.policy_state(self.exploration_policy)

    def state_dict(self) -> dict:
        return {
            "loss": self.loss.state_dict(),
            "optimizers": {name: optim.state_dict() for name, optim in self.optimizers.items()},
            "num_updates": self.num_updates,
            "policy_temperatures": {
                name: module.state_dict() for name, module in self._policy_state().items()
            },
        }

    def load_state_dict(self, state: dict) -> None:
        """Loads :meth:`state_dict`."""
        self.loss.load_state_dict(state["loss"])
        for name, optim in self.optimizers.items():
            optim.load_state_dict(state["optimizers"][name])
        # A checkpoint of a CUDA-graph run saved its groups capturable; whether this run's are
        # is for compile() to say, not the checkpoint (a capturable Adam cannot step on a CPU).
        _set_capturable(self.optimizers, False)
        self.num_updates = int(state["num_updates"])
        for name, module in self._policy_state().items():
            module.load_state_dict(state["policy_temperatures"][name])


def mean_over_updates(outputs: list[TensorDictBase]) -> TensorDict:
    """Each entry's mean over the updates that returned it (all its elements, stacked).

    With a policy delay (TD3) the critic-only updates return no actor terms: ``torch.stack`` of
    the outputs would fail on their different keys, and zeros in their place would bias the
    actor's means. An entry that every update returned gets the mean of stacking them all.
    """
    keys = dict.fromkeys(key for out in outputs for key in out.keys(True, True))
    means = {}
    for key in keys:
        values = [out.get(key) for out in outputs if key in out.keys(True, True)]
        means[key] = torch.stack(values).mean()
    return TensorDict(means, [])


def _set_capturable(optimizers: dict[str, torch.optim.Optimizer], capturable: bool) -> None:
    """Makes every Adam group capturable in a CUDA graph (or not), with its step counters where
    torch keeps them then: on the parameter's device when capturable or fused, else on the CPU."""
    for optim in optimizers.values():
        for group in optim.param_groups:
            group["capturable"] = capturable
            on_device = capturable or bool(group.get("fused"))
            for param in group["params"]:
                state = optim.state.get(param, {})
                if torch.is_tensor(state.get("step")):
                    device = param.device if on_device else torch.device("cpu")
                    state["step"] = state["step"].to(device, torch.float32)


def _captured(step: Callable, cudagraphs: bool, device: torch.device) -> Callable:
    """``step``, captured as a CUDA graph on ``device`` with ``cudagraphs``."""
    if cudagraphs:
        from tensordict.nn import CudaGraphModule

        # in_keys=[]: the step takes a whole TensorDict (the batch) and returns one. device:
        # the capture stream must be the learner's GPU's, not the current CUDA device's.
        step = CudaGraphModule(step, in_keys=[], out_keys=[], warmup=5, device=device)
    return step


def make_agent(cfg, n_obs: int, action_spec: Bounded, device: torch.device) -> Agent:
    """Builds the agent named by ``cfg.algo.name`` for a task's observation size and actions."""
    algorithm: Algorithm = get_algorithm(cfg.algo.name)
    algorithm.resolve_defaults(cfg)  # a no-op for a config from prepare_run or a checkpoint
    algo, net = cfg.algo, cfg.network
    action_spec = action_spec.to(device)
    actor = algorithm.make_actor(n_obs, action_spec, net).to(device)
    critic = algorithm.make_critic(n_obs, action_spec.shape[-1], net).to(device)
    loss = algorithm.make_loss(algo, actor, critic, action_spec)
    loss.make_value_estimator(gamma=algo.gamma)  # every algorithm's, discounting by gamma
    # The updater first: a loss warns when its target parameters are read without one.
    updater = SoftUpdate(loss, tau=algo.tau)
    policy = algorithm.make_policy(algo, loss, actor, action_spec)
    groups = algorithm.param_groups(algo, loss)
    if list(groups)[:2] != ["actor", "critic"]:
        raise ValueError(f"{algorithm!r}: param_groups must start with 'actor' and 'critic'")
    # fused=True: one kernel for the whole parameter list instead of a loop of small ops.
    optimizers = {
        name: torch.optim.Adam(group.params, lr=group.lr, fused=group.fused)
        for name, group in groups.items()
    }
    return Agent(
        algorithm=algorithm,
        loss=loss,
        updater=updater,
        exploration_policy=policy,
        eval_policy=actor,
        optimizers=optimizers,
        loss_keys={name: group.loss_key for name, group in groups.items()},
        critic_params=algorithm.critic_parameters(loss),
        policy_delay=algorithm.policy_delay(algo),
        max_grad_norm=cfg.optim.max_grad_norm,
    )
