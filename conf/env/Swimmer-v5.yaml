defaults:
  - env_schema
  - _self_

name: Swimmer-v5
