# CDPP with the mellowmax operator; values are the schema defaults (paper Tables II/III).
defaults:
  - cdpp_schema
  - _self_

name: cdpp
operator: mellowmax
