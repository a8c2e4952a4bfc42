# CDPP-B: CDPP with the Boltzmann softmax operator.
defaults:
  - cdpp_schema
  - _self_

name: cdpp_b
operator: boltzmann
