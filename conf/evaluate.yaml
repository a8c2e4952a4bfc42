# examples/evaluate.py: score a checkpoint over deterministic episodes (schema: EvaluateConfig).
defaults:
  - evaluate_config
  - _self_

hydra:
  run:
    dir: outputs/evaluate/${now:%Y-%m-%d}/${now:%H-%M-%S}
