# SLURM through hydra-submitit-launcher (pip install -e '.[cluster]'):
#   python examples/cdpp.py -m hydra/launcher=slurm algo.eta=0.15,0.05 seed=0,1,2
# One job per run; adjust partition/time to your cluster (hydra.launcher.partition=...).
defaults:
  - submitit_slurm

timeout_min: 1440
cpus_per_task: 2
gpus_per_node: 0
tasks_per_node: 1
mem_gb: 16
nodes: 1
array_parallelism: 32
