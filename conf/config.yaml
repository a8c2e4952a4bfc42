# Entry point of the training app. The schemas come from torchrl_cdpp.app.config, stored in
# Hydra's ConfigStore by register_configs(), which must run before hydra.main / compose.
defaults:
  - base_config  # the Config dataclass: every key and type
  - env: cheetah-run
  - algo: cdpp
  - logger: csv
  # Settings of one algorithm on one env preset (conf/algo_env/<algo>_<env>.yaml), if any:
  # CDPP's temperatures on the DM Control presets, where the paper's fixed values are inert.
  - optional algo_env@algo: ${algo}_${env}
  - _self_

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${algo.name}_${env.name}_s${seed}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${algo.name}_${env.name}_s${seed}
