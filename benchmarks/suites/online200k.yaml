# The ablation's follow-up on halfcheetah200k's protocol (docs/RESULTS.md, "The cdpp_online preset
# at 200k"): the cdpp_online preset against a new control, both at one pin.
# Run with:
#   python benchmarks/run_suite.py --suite online200k --task HalfCheetah-v5 --frames 200000 \
#     --seeds 0 1 2 --arms benchmarks/suites/online200k.yaml -- compile=true
arms:
  cdpp_online:
    preset: cdpp_online
    isolates: >-
      what CDPP keeps once it explores around the online networks: the Monte Carlo Mellowmax
      target with its smoothing, the alpha term and the Boltzmann sampling
  control:
    preset: ddpg_cdpp_hparams
    isolates: the reference (DDPG with CDPP's learning rates and tau)
