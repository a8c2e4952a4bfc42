defaults:
  - env_schema
  - _self_

name: Walker2d-v5
