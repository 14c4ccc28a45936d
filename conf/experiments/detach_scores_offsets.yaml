# Issue 26, arm "offsets" of the score head's gradient: the trajectory offsets are detached, the mode features stay attached: eq:cls trains the score MLP and, through the mode features, the trunk (LaneGCN's reading: it detaches its destination coordinates, not its actor features).
# docs/choices.md ("scores"); bench/results/issue26-3k/README.md.
#   lightning fit -c conf/av1.yaml -c conf/experiments/detach_scores_offsets.yaml
model:
  init_args:
    model:
      init_args:
        detach_scores: offsets
