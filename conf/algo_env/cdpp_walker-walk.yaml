# cdpp on walker-walk: DM Control rewards are at most 1 per step, where the paper's eta = 0.05 and
# beta = 1 leave Mellowmax equal to the mean and the sampling uniform (docs/MECHANISMS.md).
# Temperatures that adapt to the reward scale make both mechanisms act; algo=cdpp_paper (or
# algo.eta=0.05 algo.beta=1.0) restores the paper's literal values.
eta: auto
beta: auto
