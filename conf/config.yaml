# Entry point of the training app. The schemas come from torchrl_cdpp.app.config, stored in
# Hydra's ConfigStore by register_configs(), which must run before hydra.main / compose.
defaults:
  - base_config  # the Config dataclass: every key and type
  - env: cheetah-run
  - algo: cdpp
  - logger: csv
  - _self_

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${algo.name}_${env.name}_s${seed}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${algo.name}_${env.name}_s${seed}
