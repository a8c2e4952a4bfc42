# CDPP with the paper's literal temperatures (eta = 0.05, beta = 1) on every task, including the
# DM Control presets, whose cdpp default is eta=auto beta=auto (conf/algo_env/).
defaults:
  - cdpp_schema
  - _self_

name: cdpp
operator: mellowmax
eta: 0.05
beta: 1.0
