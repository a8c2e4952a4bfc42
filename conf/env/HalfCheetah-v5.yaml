defaults:
  - env_schema
  - _self_

name: HalfCheetah-v5
