# DDPG baseline.
defaults:
  - ddpg_schema
  - _self_

name: ddpg
