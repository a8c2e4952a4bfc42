# CDPP-B with the paper's literal temperatures (eta = 0.05, beta = 1) on every task, including
# the DM Control tasks, where cdpp_b's default is eta=auto beta=auto.
defaults:
  - cdpp_schema
  - _self_

name: cdpp_b
operator: boltzmann
eta: 0.05
beta: 1.0
