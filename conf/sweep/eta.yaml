# W&B sweep over CDPP's eta (not a Hydra config group: nothing lists it in defaults).
# Start it with: wandb sweep conf/sweep/eta.yaml && wandb agent <sweep id>
program: examples/cdpp.py
method: grid
metric:
  name: eval/return
  goal: maximize
parameters:
  algo.eta:
    values: [0.15, 0.05, 0.005, 0.0005]
  # The paper's Fig. 8 kept eq. 22's beta = 1 (on DM Control tasks the default is auto).
  algo.beta:
    value: 1.0
  seed:
    values: [0, 1, 2]
  logger:
    value: wandb
# Hydra takes key=value overrides, without the leading dashes W&B adds by default.
command:
  - ${env}
  - python
  - ${program}
  - ${args_no_hyphens}
