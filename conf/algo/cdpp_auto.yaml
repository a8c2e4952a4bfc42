# CDPP with automatic temperatures on every task: eta and beta adapt so that the normalised
# Mellowmax and sampling entropies track algo.eta_target_entropy and algo.beta_target_entropy.
defaults:
  - cdpp_schema
  - _self_

name: cdpp
operator: mellowmax
eta: auto
beta: auto
