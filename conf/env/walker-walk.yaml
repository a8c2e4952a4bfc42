defaults:
  - env_schema
  - _self_

name: walker-walk
