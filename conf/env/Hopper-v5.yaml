defaults:
  - env_schema
  - _self_

name: Hopper-v5
