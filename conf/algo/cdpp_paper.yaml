# CDPP with the paper's literal temperatures (eta = 0.05, beta = 1) on every task, including the
# DM Control tasks, where the cdpp default (eta and beta null) resolves to eta=auto beta=auto.
defaults:
  - cdpp_schema
  - _self_

name: cdpp
operator: mellowmax
eta: 0.05
beta: 1.0
