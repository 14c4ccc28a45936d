# Issue 16, experiment 2: the score head on detached trajectories and mode features (LaneGCN), so eq:cls's
# gradients reach only the score MLP. conf/av1.yaml and conf/av2.yaml set this since issue 16's runs
# (bench/results/issue16-3k, arm "detached"); on them this overlay changes nothing, and
# conf/experiments/attached_scores.yaml gives the other arm.
#   lightning fit -c conf/av1.yaml -c conf/experiments/detached_scores.yaml   (= conf/av1.yaml alone)
model:
  init_args:
    model:
      init_args:
        detach_scores: true
