# What the main command gives at its defaults (docs/RESULTS.md, "cheetah-run at the defaults"):
# `python examples/cdpp.py env=cheetah-run` runs CDPP with automatic temperatures, eagerly (no
# compile), and this suite runs exactly that, beside the paper's fixed temperatures and SAC.
#
# Protocol, fixed before the first run: no Holm family; the score (mean of the last 4
# evaluations) and the area (mean evaluation return from 20k to 100k) per arm with intervals,
# Welch's interval of each difference from cdpp (exploratory), and whether the mechanisms acted
# (the sampling and Mellowmax entropies and kl_term of both CDPP arms).
#
# Run with (no overrides: the main command's defaults):
#   python benchmarks/run_suite.py --suite cheetahrun100k_defaults --task cheetah-run \
#     --frames 100000 --seeds 0 1 2 3 4 --arms benchmarks/suites/cheetahrun100k_defaults.yaml \
#     --jobs 1 --results <main checkout>/benchmarks/results
# Analyse with:
#   python -m torchrl_cdpp.analysis benchmarks/results/cheetahrun100k_defaults \
#     --frames 100000 --budgets 25000 50000 100000 --area 20000 100000 --reference cdpp
arms:
  cdpp:
    isolates: the main command at its defaults (automatic temperatures on DM Control)
  cdpp_paper:
    preset: cdpp_paper
    isolates: the automatic temperatures (the paper's fixed eta = 0.05, beta = 1 instead)
  sac:
    preset: sac
    overrides: [optim.batch_size=256]
    isolates: what a user would pick instead (SAC at the usual batch of 256)
