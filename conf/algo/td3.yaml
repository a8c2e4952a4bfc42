# TD3 baseline (TorchRL TD3Loss): policy delay 2, target noise 0.2 clipped at 0.5.
defaults:
  - td3_schema
  - _self_

name: td3
