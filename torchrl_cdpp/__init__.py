"""torchrl-cdpp: Continuous Dynamic Policy Programming as native TorchRL components.

CDPP (Shang et al., IEEE TNNLS 2024) is DDPG with a relative-entropy-regularised critic target:
the hard max of Q-learning becomes a Mellowmax over a Monte Carlo set of actions (eq. 19), and
exploration samples from a Boltzmann distribution over the critic's scores (Algorithm 2).

The core components import no environment library, Hydra or W&B; the training app lives in
:mod:`torchrl_cdpp.app`.
"""

from torchrl_cdpp.actor import BoltzmannSamplingActor, BoltzmannSamplingModule
from torchrl_cdpp.loss import CDPPLoss
from torchrl_cdpp.nstep import NStepReturns
from torchrl_cdpp.operators import boltzmann_softmax, mellowmax
from torchrl_cdpp.sampling import monte_carlo_actions
from torchrl_cdpp.value import BoltzmannEstimator, MellowmaxEstimator

__all__ = [
    "BoltzmannEstimator",
    "BoltzmannSamplingActor",
    "BoltzmannSamplingModule",
    "CDPPLoss",
    "MellowmaxEstimator",
    "NStepReturns",
    "boltzmann_softmax",
    "mellowmax",
    "monte_carlo_actions",
]

__version__ = "0.1.0"
