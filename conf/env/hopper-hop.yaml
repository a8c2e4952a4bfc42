defaults:
  - env_schema
  - _self_

name: hopper-hop
