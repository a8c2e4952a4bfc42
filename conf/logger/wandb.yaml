# Weights & Biases; use logger.mode=offline without network access (sync later).
defaults:
  - logger_schema
  - _self_

backend: wandb
mode: online
