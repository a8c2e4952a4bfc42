"""CDPP and CDPP-B (the Boltzmann operator): the paper's algorithm, on :class:`CDPPLoss`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.objectives import LossModule

from torchrl_cdpp import BoltzmannSamplingActor, CDPPLoss
from torchrl_cdpp.app.algorithms.base import AlgoConfig, Algorithm
from torchrl_cdpp.app.devices import resolve_mc_dtype
from torchrl_cdpp.app.envs import check_env_name
from torchrl_cdpp.app.settings import setting
from torchrl_cdpp.operators import OPERATORS as _OPERATOR_FUNCTIONS
from torchrl_cdpp.temperature import (
    AUTO,
    BETA_TARGET_ENTROPY,
    ETA_TARGET_ENTROPY,
    PAPER_BETA,
    PAPER_ETA,
)
from torchrl_cdpp.value import KL_CENTERS

__all__ = ["CDPP", "CDPPConfig", "MC_DTYPES", "OPERATORS", "resolve_cdpp_temperatures"]

OPERATORS = tuple(_OPERATOR_FUNCTIONS)  # algo.operator: the core's soft maximums
MC_DTYPES = ("float32", "bfloat16", "auto")  # algo.mc_dtype; auto: torchrl_cdpp.app.devices
MAX_INVERSE_TEMPERATURE = 1e4
MAX_MC_SAMPLES = 4096
MAX_NOISE_STD = 100.0
MAX_KL_COEFFICIENT = 1e3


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
        le=MAX_KL_COEFFICIENT,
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
        loss = CDPPLoss(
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
        )
        loss.make_value_estimator(gamma=algo.gamma)
        return loss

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

    def critic_terms(self, loss, batch: TensorDictBase):
        """As DDPG's, after ``CDPPLoss.forward``'s check that the batch has every entry it reads."""
        loss._check_in_keys(batch)
        return super().critic_terms(loss, batch)

    def resolve_defaults(self, cfg: Any) -> None:
        """``eta`` / ``beta`` left at null: :func:`resolve_cdpp_temperatures`."""
        resolve_cdpp_temperatures(cfg)
