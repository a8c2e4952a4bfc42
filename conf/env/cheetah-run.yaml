defaults:
  - env_schema
  - _self_

name: cheetah-run
