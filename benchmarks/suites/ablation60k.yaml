# The ablation of CDPP on Gymnasium HalfCheetah-v5 (docs/RESULTS.md, "Ablation on HalfCheetah-v5").
# Each arm differs from `cdpp` (the paper's settings) in one thing; cdpp_klpolicy09 changes two.
# Run with:
#   python benchmarks/run_suite.py --suite ablation60k --task HalfCheetah-v5 --frames 60000 \
#     --seeds 0 1 2 3 4 --arms benchmarks/suites/ablation60k.yaml -- compile=true
arms:
  cdpp:
    isolates: the reference (the paper's settings; on Gymnasium eta = 0.05, beta = 1)
  control:
    preset: ddpg_cdpp_hparams
    isolates: all of CDPP's machinery (DDPG with CDPP's learning rates and tau)
  cdpp_alpha0:
    preset: cdpp
    overrides: [algo.alpha=0]
    isolates: the relative-entropy term
  cdpp_noise0:
    preset: cdpp
    overrides: [algo.noise_std=0]
    isolates: the smoothing and the term together (target = DDPG's, term = 0)
  cdpp_beta0:
    preset: cdpp
    overrides: [algo.beta=0]
    isolates: the critic-guided choice of exploration actions (uniform among the candidates)
  cdpp_online:
    preset: cdpp
    overrides: [algo.policy_use_target=false]
    isolates: exploring around the target networks
  cdpp_klpolicy:
    preset: cdpp
    overrides: [algo.kl_center=policy]
    isolates: the advantage reading of the term (alpha 1, no fixed point)
  cdpp_klpolicy09:
    preset: cdpp
    overrides: [algo.kl_center=policy, algo.alpha=0.9]
    isolates: the same with advantage learning's bounded gaps
  "null":
    preset: cdpp
    overrides: [algo.noise_std=0, algo.beta=0, algo.policy_use_target=false]
    seeds: [0, 1]
    isolates: a code-path check (should match control)
