r"""Analysis of a benchmark suite: curves, steps-to-threshold, overestimation, tables.

    python -m torchrl_cdpp.analysis benchmarks/results/cheetah100k [--frames 100000]

Reads ``<results>/<task>/<algo>/seed<k>/metrics.csv`` (the app's long format) and
``status.json`` (how the run ended) and writes, in ``<results>/analysis/``: ``curves_<task>.png``
(mean and standard-deviation band of the evaluation return per algorithm, the paper's Fig. 3
style), ``steps_to_threshold_<task>.png`` (Fig. 4 style), ``overestimation_<task>.png`` (Fig. 11
style), ``policy_shift_<task>.png`` (Fig. 10 style), the CDPP mechanism diagnostics
(``sampling_entropy_<task>.png``, ``mellowmax_entropy_<task>.png``, ``kl_term_<task>.png``),
``scores_<task>.png`` (interval estimates) and ``summary.md``: the return at each budget, final
and max, mean +- std over seeds with the number of seeds that reached it; the return at each
budget and each run's score (its mean over the last evaluations) with a bootstrap confidence
interval over seeds, the difference of means from a reference algorithm with Welch's 95%
interval, Welch's t-test and the probability of improvement; the largest drop of each curve
below its running best (stability); and the per-algorithm means of the diagnostics. A
diagnostic's plot switches to a symmetric-log y-axis where one algorithm's level is more than
ten times another's, so that an arm whose critic grew far steeper does not flatten the rest onto
zero.

Only complete runs enter the plots and tables. A run with a ``status.json`` is complete when it
says "finished" and its last evaluation is at ``--frames`` (default: the latest evaluation step
of any run of the task); one without (an older run) when its last evaluation is there. Every
other run directory is listed in ``summary.md`` with the step it reached, as "diverged" (its
status says so: a non-finite stop, exit 3) or "unfinished" (in progress or stopped), with a
table of each algorithm's finished, unfinished and diverged seeds, so a partial suite cannot
pass for a finished one. A run whose ``status.json`` counts other gradient updates than an
uninterrupted run of its config makes to the same frames is listed in a table of its own.
``--no-plots`` writes ``summary.md`` alone (the same tables, no figure drawn: seconds faster).

A suite with a primary endpoint, such as the HalfCheetah-v5 ablation, adds:

- ``--reference A B ...``: several references; each gets a significance table.
- ``--area START END``: the area measure, each run's mean evaluation return from START to END
  inclusive, per algorithm with a t-interval and a bootstrap interval (out of how many runs),
  and Welch's test against each reference.
- ``--family ARM:REF ...``: the comparisons of the area measure that Holm's correction covers;
  every other test is reported uncorrected and labelled exploratory.
- ``--effect "NAME=A:B" ...`` and/or ``--effects-file FILE`` (YAML or JSON, ``name: [A, B]``):
  the decomposition table, the area of arm A minus that of arm B with Welch's interval and p.
- the landscape table, whenever the runs logged the probe (``diag/action_grad_norm``,
  ``diag/local_curvature``): those, ``train/kl_term``, ``train/psi_spread`` and
  ``diag/overestimation`` per run after ``--landscape-after`` (default: half the largest
  budget) or at ``--landscape-at`` steps, then mean +- std over seeds.

    python -m torchrl_cdpp.analysis benchmarks/results/ablation60k --frames 60000 \
        --budgets 30000 45000 60000 --threshold 1000 2000 --area 20000 60000 \
        --reference cdpp control --family control:cdpp cdpp_alpha0:cdpp cdpp_noise0:cdpp \
        cdpp_beta0:cdpp cdpp_online:cdpp cdpp_klpolicy:cdpp cdpp_klpolicy09:cdpp \
        --effect "target-actor exploration=cdpp_online:cdpp" \
        "critic-guided choice=cdpp_beta0:cdpp" "alpha term=cdpp_alpha0:cdpp" \
        "smoothing=cdpp_noise0:cdpp_alpha0" "kl_center policy=cdpp_klpolicy:cdpp" \
        "kl_center policy, alpha 0.9=cdpp_klpolicy09:cdpp"

Several suites of one task on one axis (the README's figure): ``figure`` draws every arm's
evaluation-return curve from each suite's complete runs, the mean over seeds with a +- std band,
one line style per suite:

    python -m torchrl_cdpp.analysis figure benchmarks/results/halfcheetah200k \
        benchmarks/results/online200k --task HalfCheetah-v5 --frames 200000 \
        --out docs/images/halfcheetah.png

The modules, each with one job: :mod:`~torchrl_cdpp.analysis.loading` (run directories,
``status.json``, ``metrics.csv``, which runs are complete), :mod:`~torchrl_cdpp.analysis.statistics`
(the per-run measures, intervals and tests), :mod:`~torchrl_cdpp.analysis.plots` (the figures),
:mod:`~torchrl_cdpp.analysis.report` (the markdown tables and ``summary.md``) and
:mod:`~torchrl_cdpp.analysis.cli` (the command line). The package is the app's side: it needs
the ``app`` extra (pandas, SciPy, statsmodels, matplotlib), and ``import torchrl_cdpp`` never
imports it.
"""
