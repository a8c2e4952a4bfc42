"""CDPP and CDPP-B (the Boltzmann operator): the paper's algorithm, on :class:`CDPPLoss`.

Beside its schema and its :class:`CDPP` algorithm: the precision of its Monte Carlo target
(:func:`resolve_mc_dtype`, ``algo.mc_dtype``) and the check that its mechanisms act
(:class:`InertMechanismWarning`), which the trainer runs through :meth:`CDPP.update_check`.

Example:
    >>> import torch
    >>> resolve_mc_dtype("auto", torch.device("cpu"), flags="fpu sse2 avx2 avx512f avx512_bf16")
    torch.bfloat16
    >>> resolve_mc_dtype("auto", torch.device("cpu"), flags="fpu sse2 avx2 avx512f")
    torch.float32
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.objectives import LossModule

from torchrl_cdpp import BoltzmannSamplingActor, CDPPLoss
from torchrl_cdpp.app.algorithms.base import (
    FLOAT_BYTES,
    FORWARD_FLOP,
    AlgoConfig,
    Algorithm,
    Cost,
    UpdateCheck,
)
from torchrl_cdpp.app.devices import bf16_matmul_units, resolve_device
from torchrl_cdpp.app.envs import check_env_name
from torchrl_cdpp.app.settings import setting
from torchrl_cdpp.operators import OPERATORS as _OPERATOR_FUNCTIONS
from torchrl_cdpp.temperature import (
    AUTO,
    BETA_TARGET_ENTROPY,
    ETA_TARGET_ENTROPY,
    PAPER_BETA,
    PAPER_ETA,
    AutoTemperature,
)
from torchrl_cdpp.value import KL_CENTERS

__all__ = [
    "CDPP",
    "MC_DTYPES",
    "MC_DTYPE_NAMES",
    "OPERATORS",
    "CDPPConfig",
    "InertMechanismWarning",
    "active_when_inert",
    "resolve_cdpp_temperatures",
    "resolve_mc_dtype",
]

OPERATORS = tuple(_OPERATOR_FUNCTIONS)  # algo.operator: the core's soft maximums
#: The values of ``algo.mc_dtype`` and the dtypes they name (``auto``: :func:`resolve_mc_dtype`).
MC_DTYPE_NAMES = {"float32": torch.float32, "bfloat16": torch.bfloat16}
MC_DTYPES = (*MC_DTYPE_NAMES, "auto")
MAX_INVERSE_TEMPERATURE = 1e4
MAX_MC_SAMPLES = 4096
MAX_NOISE_STD = 100.0


@dataclass
class CDPPConfig(AlgoConfig):
    """CDPP and CDPP-B (Boltzmann operator), defaults from the paper's Tables II and III."""

    name: str = "cdpp"
    tau: float = 5e-3
    actor_lr: float = 5e-5
    critic_lr: float = 5e-4
    # Typed Any: OmegaConf has no float-or-string type.
    eta: Any = setting(
        None,
        gt=0,
        le=MAX_INVERSE_TEMPERATURE,
        auto=True,
        doc="the target operator's inverse temperature: a number in (0, 1e4], 'auto', or null "
        "(null: 'auto' on DM Control tasks, the paper's 0.05 on Gymnasium ones); the operator "
        "is within log(m+1)/eta of the max, so beyond 1e4 it no longer changes",
    )
    eta_target_entropy: float = setting(
        ETA_TARGET_ENTROPY,
        gt=0,
        lt=1,
        doc="with eta=auto, the normalised operator entropy eta tracks, in (0, 1)",
    )
    num_samples: int = setting(
        30,
        ge=1,
        le=MAX_MC_SAMPLES,
        doc="Monte Carlo actions m of the critic target; at most 4096, as each update runs the "
        "critic on 2 x batch x (m+1) rows, and the run is refused when that is beyond the "
        "memory or cost budget",
    )
    noise_std: float = setting(
        0.1,
        ge=0,
        le=MAX_NOISE_STD,
        doc="std of the critic target's sampling noise, in action units; at most 100, beyond "
        "which every sample is clipped to a bound",
    )
    alpha: float = setting(
        1.0,
        ge=0,
        le=1e3,
        doc="coefficient of the critic target's relative-entropy term, Psi^-(s, a) - M(s) "
        "(eq. 19); at most 1e3, where that term already outweighs the rest of the target by "
        "three orders",
    )
    kl_center: str = setting(
        "action",
        choices=KL_CENTERS,
        doc="centre of the KL term's current-state set: 'action' (the replayed action, the "
        "paper's) or 'policy' (the target actor's, an extension: docs/MECHANISMS.md)",
    )
    operator: str = setting(
        "mellowmax", choices=OPERATORS, doc="the soft maximum of the critic target"
    )
    mc_dtype: str = setting(
        "float32",
        choices=MC_DTYPES,
        doc="dtype of the target critic's hidden matmuls on the Monte Carlo sets; auto: "
        "bfloat16 where the device has bfloat16 matrix units",
    )
    policy_num_samples: int = setting(
        50,
        ge=1,
        le=MAX_MC_SAMPLES,
        doc="candidate actions the Boltzmann policy scores per environment step; at most 4096, "
        "as each one runs the critic",
    )
    policy_noise_std: float = setting(
        0.1,
        ge=0,
        le=MAX_NOISE_STD,
        doc="std of the policy's candidate noise, in action units; at most 100, beyond which "
        "every candidate is clipped to a bound",
    )
    beta: Any = setting(
        None,
        ge=0,
        le=MAX_INVERSE_TEMPERATURE,
        auto=True,
        doc="the Boltzmann policy's inverse temperature: a number in [0, 1e4], 'auto', or null "
        "(null: 'auto' on DM Control tasks, the paper's 1 on Gymnasium ones); beyond 1e4 it "
        "picks the best candidate already",
    )
    beta_target_entropy: float = setting(
        BETA_TARGET_ENTROPY,
        gt=0,
        lt=1,
        doc="with beta=auto, the normalised sampling entropy beta tracks, in (0, 1)",
    )
    policy_use_target: bool = setting(True, doc="explore with the target networks, as in the paper")


def resolve_cdpp_temperatures(cfg: Any) -> None:
    """Fills a CDPP config's ``algo.eta`` / ``algo.beta`` left at null, in place.

    Null means: ``"auto"`` on DM Control tasks, whose rewards (at most 1 per step) leave the
    paper's fixed values inert (docs/MECHANISMS.md), and the paper's values (0.05, 1) on
    Gymnasium tasks. The task's backend decides, not the env preset's name. Explicit values
    are left as they are. This is :meth:`CDPP.resolve_defaults`.

    Example:
        >>> from torchrl_cdpp.app.config import Config, EnvConfig
        >>> cfg = Config(algo=CDPPConfig())
        >>> resolve_cdpp_temperatures(cfg)
        >>> cfg.algo.eta, cfg.algo.beta
        ('auto', 'auto')
        >>> cfg = Config(env=EnvConfig(name="HalfCheetah-v5"), algo=CDPPConfig(beta=0.5))
        >>> resolve_cdpp_temperatures(cfg)
        >>> cfg.algo.eta, cfg.algo.beta
        (0.05, 0.5)
    """
    algo = cfg.algo
    if algo.eta is not None and algo.beta is not None:
        return
    dm_control = check_env_name(cfg.env.name, cfg.env.backend) == "dm_control"
    if algo.eta is None:
        algo.eta = AUTO if dm_control else PAPER_ETA
    if algo.beta is None:
        algo.beta = AUTO if dm_control else PAPER_BETA


def resolve_mc_dtype(
    name: str, device: torch.device, *, flags: str | None = None, log: bool = False
) -> torch.dtype:
    """The dtype ``algo.mc_dtype=name`` means on ``device``.

    ``float32`` and ``bfloat16`` are taken as they are; ``auto`` is bfloat16 where
    :func:`~torchrl_cdpp.app.devices.bf16_matmul_units` finds bfloat16 matrix units (``flags``:
    CPU flags to use instead of ``/proc/cpuinfo``'s) and float32 elsewhere, where bfloat16 would
    be emulated and slower. With ``log``, the choice of ``auto`` and its reason are printed
    (one line).
    """
    if name in MC_DTYPE_NAMES:
        return MC_DTYPE_NAMES[name]
    if name != "auto":
        raise ValueError(f"mc_dtype name must be one of {list(MC_DTYPES)}, got {name!r}.")
    reason = bf16_matmul_units(device, flags)
    dtype = torch.bfloat16 if reason else torch.float32
    if log:
        why = reason if reason else f"no bfloat16 matrix units found on {torch.device(device)}"
        print(f"algo.mc_dtype=auto: {str(dtype).removeprefix('torch.')} ({why})", flush=True)
    return dtype


def active_when_inert(algo) -> list[str]:
    """What of CDPP still acts when its two softmaxes are inert, for a run's ``algo`` config.

    Inert temperatures make Mellowmax the mean and the Boltzmann sampling uniform, but three
    parts of CDPP do not depend on them: the relative-entropy term (unless ``alpha = 0``), the
    target smoothed over noisy actions (unless ``noise_std = 0``) and exploration around the
    target networks (``policy_use_target``). Empty when none of them is on.

    Example:
        >>> from types import SimpleNamespace
        >>> algo = SimpleNamespace(alpha=0.0, noise_std=0.1, policy_use_target=False)
        >>> active_when_inert(algo)  # doctest: +ELLIPSIS
        ['the critic target smoothed over noisy actions (algo.noise_std=0.1...']
    """
    active = []
    if algo.alpha > 0:
        active.append(
            f"the relative-entropy term (algo.alpha={algo.alpha}, logged before alpha as "
            "train/kl_term; it is small in the first updates and grows with training)"
        )
    if algo.noise_std > 0:
        active.append(
            f"the critic target smoothed over noisy actions (algo.noise_std={algo.noise_std}: "
            "the mean of Psi^- over the Monte Carlo set, not Psi^- at the centre)"
        )
    if algo.policy_use_target:
        active.append(
            "exploration around the target actor and critic (algo.policy_use_target=true)"
        )
    return active


class InertMechanismWarning(UpdateCheck):
    """Warns once if CDPP's softmaxes were inert over the first ``window`` updates.

    Both normalised entropies (``train/mellowmax_entropy`` and ``train/sampling_entropy``)
    above ``threshold`` on average mean that Mellowmax is the mean and the sampling is uniform.
    That does not make the run DDPG: ``active`` names what still differs from DDPG with CDPP's
    learning rates and tau (:func:`active_when_inert` of the run's config). Fed each batch's
    ``train/`` log (tensors: nothing is read on the host before the window closes).

    Example:
        >>> import torch
        >>> check = InertMechanismWarning(window=2, active=["the relative-entropy term"])
        >>> log = {"train/mellowmax_entropy": torch.tensor(0.999),
        ...        "train/sampling_entropy": torch.tensor(0.998)}
        >>> check.observe(1, log)
        >>> print(check.observe(1, log))  # doctest: +ELLIPSIS
        warning: CDPP's softmaxes are inert at this reward scale...Still active: the relative-entropy term...
    """

    def __init__(
        self, window: int = 1000, threshold: float = 0.99, active: list[str] | None = None
    ) -> None:
        self.window, self.threshold = window, threshold
        self.active = list(active or ())
        self.updates = 0
        self.sums = None
        self.done = False

    def observe(self, updates: int, train_log: Mapping[str, Any]) -> str | None:
        """Adds ``updates`` updates and their mean entropies; the warning once it is due."""
        mellowmax_entropy = train_log.get("train/mellowmax_entropy")
        sampling_entropy = train_log.get("train/sampling_entropy")
        if self.done or updates <= 0 or mellowmax_entropy is None or sampling_entropy is None:
            return None
        mellowmax_entropy = torch.as_tensor(mellowmax_entropy)
        sampling_entropy = torch.as_tensor(sampling_entropy, device=mellowmax_entropy.device)
        values = torch.stack([mellowmax_entropy, sampling_entropy]).detach().double() * updates
        self.sums = values if self.sums is None else self.sums + values
        self.updates += updates
        return self.finish() if self.updates >= self.window else None

    def finish(self) -> str | None:
        """Closes the window early (a run shorter than it); returns the warning if it is due."""
        if self.done or self.sums is None:
            return None
        self.done = True
        mellowmax, sampling = (self.sums / self.updates).cpu().tolist()  # the one host read
        if min(mellowmax, sampling) <= self.threshold:
            return None
        if self.active:
            rest = (
                "; ".join(self.active)
                + ". So the run still differs from DDPG with CDPP's learning rates and tau"
            )
        else:
            rest = (
                "nothing else of CDPP (alpha = 0, noise_std = 0, online exploration): the run "
                "is DDPG with CDPP's learning rates and tau, exploring with Gaussian-like noise"
            )
        return (
            f"warning: CDPP's softmaxes are inert at this reward scale: over the first "
            f"{self.updates} updates the normalised Mellowmax entropy was {mellowmax:.4f} and the "
            f"sampling entropy {sampling:.4f} (1 means no effect; both are above "
            f"{self.threshold}), so Mellowmax is the mean and the Boltzmann sampling uniform. "
            f"Still active: {rest}. To make the softmaxes act: algo.eta=auto algo.beta=auto "
            "(temperatures that adapt to the reward scale), env.reward_scale=C (rescales the "
            "rewards the loss sees, for every algorithm), or larger algo.eta and algo.beta. "
            "See docs/MECHANISMS.md#two-remedies."
        )


class CDPP(Algorithm):
    """CDPP (``cdpp``) and CDPP-B (``cdpp_b``, ``operator=boltzmann``): one schema, two names.

    The loss is :class:`~torchrl_cdpp.CDPPLoss` (the Mellowmax or Boltzmann target of eq. 19
    and the KL-regularised actor loss); the exploration policy is Algorithm 2's Boltzmann
    sampling around the target actor, scored by the target critic.
    """

    name = "cdpp"
    config = CDPPConfig
    schema_name = "cdpp_schema"  # CDPP-B's YAML files name it too

    def make_loss(self, algo, actor, critic, action_spec) -> LossModule:
        # The target's critic runs on the learner's device, where the critic's parameters are;
        # the exploration policy (BoltzmannSamplingActor.from_loss) stays in float32 whatever
        # this is.
        device = next(critic.parameters()).device
        mc_dtype = resolve_mc_dtype(algo.mc_dtype, device, log=True)
        return CDPPLoss(
            actor,
            critic,
            action_spec=action_spec,
            eta=algo.eta,
            eta_target_entropy=algo.eta_target_entropy,
            num_samples=algo.num_samples,
            noise_std=algo.noise_std,
            alpha=algo.alpha,
            kl_center=algo.kl_center,
            operator=algo.operator,
            mc_dtype=mc_dtype,
            loss_function=algo.loss_function,
        )

    def make_policy(self, algo, loss, actor, action_spec) -> TensorDictModuleBase:
        # Algorithm 2: Boltzmann sampling around the target actor, scored by the target critic.
        return BoltzmannSamplingActor.from_loss(
            loss,
            use_target=algo.policy_use_target,
            num_samples=algo.policy_num_samples,
            noise_std=algo.policy_noise_std,
            beta=algo.beta,
            beta_target_entropy=algo.beta_target_entropy,
        )

    def resolve_defaults(self, cfg: Any) -> None:
        """``eta`` / ``beta`` left at null (:func:`resolve_cdpp_temperatures`), and
        ``mc_dtype=auto``: the dtype it picks on the run's device, which a run resumed or
        evaluated on another machine must keep."""
        resolve_cdpp_temperatures(cfg)
        if cfg.algo.mc_dtype == "auto":
            dtype = resolve_mc_dtype("auto", resolve_device(cfg.device), log=True)
            cfg.algo.mc_dtype = str(dtype).removeprefix("torch.")

    # -- the loop's hooks --------------------------------------------------------------------

    def policy_diagnostics(self, policy):
        """The Boltzmann sampling's normalised entropy, of every exploring step."""
        return {"sampling_entropy": policy[-1].entropy_key}

    def policy_state(self, policy):
        """The policy's temperature with ``beta="auto"`` (its networks are the loss's)."""
        return {
            name: module
            for name, module in policy.named_modules()
            if isinstance(module, AutoTemperature)
        }

    def after_actor_step(self, policy, batch):
        """``beta="auto"``: adapted on replay states, as exploration would score them.

        After the actor step, not the critic's: it scores the exploring networks (the targets by
        default), which move only in that step.
        """
        if policy[-1].beta_tuner is not None:
            policy.adapt_temperature(batch)

    def update_metrics(self, means, policy):
        """The target's mechanisms (relative-entropy term, Mellowmax entropy, spread of Psi,
        eta), then the policy's inverse temperature beta."""
        names = ("alpha", "kl_term", "mellowmax_entropy", "psi_spread", "eta")
        metrics = {name: means[name] for name in names if name in means.keys()}
        metrics["beta"] = policy[-1].current_beta()
        return metrics

    def cost(self, cfg, n_obs, n_act, critic_parameters):
        """Two Monte Carlo sets (s' and s) of m+1 actions per row of a batch, each action
        through the critic, and the policy's candidates scored by the critic at every step."""
        algo, hidden = cfg.algo, [int(h) for h in cfg.network.hidden_sizes]
        rows = 2 * int(cfg.optim.batch_size) * (int(algo.num_samples) + 1)
        candidates = float(cfg.collector.env_per_collector) * int(algo.policy_num_samples)
        return Cost(
            update_bytes=rows * FLOAT_BYTES * (n_obs + n_act + sum(hidden)),
            update_flop=float(rows) * FORWARD_FLOP * critic_parameters,
            step_flop=candidates * FORWARD_FLOP * critic_parameters,
            memory="Monte Carlo sets",
            update_key="num_samples",
            update_ratio=algo.num_samples / self.config().num_samples,
            step_key="policy_num_samples",
        )

    def update_check(self, algo):
        """:class:`InertMechanismWarning`, naming what still acts for ``algo``."""
        return InertMechanismWarning(active=active_when_inert(algo))

    def reference_note(self):
        """What the null temperatures resolve to."""
        return (
            "**The null temperatures.** CDPP's `algo.eta` and `algo.beta` default to null, which "
            f"the algorithm resolves when the run starts and records in its `config.yaml`: `{AUTO}` "
            "(adapted to the entropy targets `algo.eta_target_entropy` and "
            "`algo.beta_target_entropy`) on DM Control tasks, and the paper's literal "
            f"`eta={PAPER_ETA}`, `beta={PAPER_BETA}` on Gymnasium ones. A number or `auto` set on "
            "the command line or by a preset is kept as it is."
        )
