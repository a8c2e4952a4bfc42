"""Command-line application around the CDPP components: configs, environments, rendering.

Nothing here is imported by the core package, so ``import torchrl_cdpp`` never pulls in
Hydra, DM Control or Gymnasium.
"""
