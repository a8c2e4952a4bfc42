# Several runs in parallel on one machine through hydra-joblib-launcher (pip install -e '.[cluster]'):
#   OMP_NUM_THREADS=1 python examples/cdpp.py -m hydra/launcher=local seed=0,1
# Give each run one thread (OMP_NUM_THREADS=1) and at most one run per core.
defaults:
  - joblib

n_jobs: 2
backend: loky
