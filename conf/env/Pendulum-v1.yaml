defaults:
  - env_schema
  - _self_

name: Pendulum-v1
