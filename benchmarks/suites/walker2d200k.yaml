# A further task of the paper's Table IV, Gymnasium Walker2d-v5, at 200k steps, with the arms and
# protocol of hopper200k (ready to start; not run yet): CDPP at the paper's settings against the
# paper's DDPG, CDPP's own control, the recommended cdpp_online preset and SAC as a user would
# configure it.
#
# Protocol, fixed before the first run:
#   primary endpoint: the area, each run's mean evaluation return from 20k to 200k steps;
#   Holm family (four Welch tests against cdpp): ddpg, control, cdpp_online, sac;
#   exploratory: the score (mean of the last 4 evaluations), the return at 100k and 200k, steps
#   to 1000 and 2000, the policy shift, the overestimation, the landscape probe, and every CDPP
#   arm's sampling and Mellowmax entropies and kl_term; diverged or unfinished seeds are listed
#   per arm; the detectable difference comes from the seeds' observed spread, after Holm.
#
# Run with (from a worktree pinned at one commit; finished runs are skipped, stopped ones resume):
#   python benchmarks/run_suite.py --suite walker2d200k --task Walker2d-v5 --frames 200000 \
#     --seeds 0 1 2 3 4 --arms benchmarks/suites/walker2d200k.yaml --jobs 1 \
#     --results <main checkout>/benchmarks/results -- compile=true
# Analyse with:
#   python -m torchrl_cdpp.analysis benchmarks/results/walker2d200k --frames 200000 \
#     --budgets 50000 100000 200000 --threshold 1000 2000 --area 20000 200000 --reference cdpp \
#     --family ddpg:cdpp control:cdpp cdpp_online:cdpp sac:cdpp
arms:
  cdpp:
    isolates: the reference (the paper's settings; on Gymnasium eta = 0.05, beta = 1)
  cdpp_online:
    preset: cdpp_online
    isolates: exploring around the target networks (the recommended preset on a second task)
  ddpg:
    isolates: the paper's claim (Table IV's DDPG)
  control:
    preset: ddpg_cdpp_hparams
    isolates: all of CDPP's machinery (DDPG with CDPP's learning rates and tau)
  sac:
    preset: sac
    overrides: [optim.batch_size=256]
    isolates: what a user would pick instead (SAC at the usual batch of 256)
