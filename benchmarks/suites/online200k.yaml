# The ablation's follow-up on halfcheetah200k's protocol (docs/RESULTS.md, "The cdpp_online preset
# at 200k"): the cdpp_online preset against a new control, both at one pin.
# Run with:
#   python benchmarks/run_suite.py --suite online200k --task HalfCheetah-v5 --frames 200000 \
#     --seeds 0 1 2 --arms benchmarks/suites/online200k.yaml -- compile=true
arms:
  cdpp_online:
    preset: cdpp_online
    isolates: CDPP exploring around the online networks (the ablation's best CDPP variant)
  control:
    preset: ddpg_cdpp_hparams
    isolates: all of CDPP's machinery (DDPG with CDPP's learning rates and tau)
