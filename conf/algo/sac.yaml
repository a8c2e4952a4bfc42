# SAC baseline (TorchRL SACLoss) with automatic entropy tuning.
defaults:
  - sac_schema
  - _self_

name: sac
