defaults:
  - env_schema
  - _self_

name: LunarLanderContinuous-v3
