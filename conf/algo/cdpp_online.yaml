# CDPP exploring around the online actor and critic instead of the target ones (the paper's
# Algorithm 2 uses the targets); everything else is cdpp's: the critic target, and the
# temperatures (the paper's on Gymnasium tasks, automatic on DM Control). Measured on
# HalfCheetah-v5 only (docs/RESULTS.md). For CDPP-B: algo=cdpp_b algo.policy_use_target=false.
defaults:
  - cdpp_schema
  - _self_

name: cdpp
operator: mellowmax
policy_use_target: false
