# A control: DDPG with CDPP's learning rates and tau (paper Table III), which separates CDPP's
# hyperparameters from its mechanisms (the Mellowmax target and the Boltzmann sampling).
defaults:
  - ddpg_schema
  - _self_

name: ddpg
tau: 5e-3
actor_lr: 5e-5
critic_lr: 5e-4
