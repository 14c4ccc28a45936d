# Issue 16, experiment 2, the other arm: eq:cls's gradients reach the trajectory heads and the trunk
# through the score head's inputs (the default before issue 16). The configs (conf/av1.yaml,
# conf/av2.yaml) detach them, as LaneGCN does: docs/choices.md, bench/README.md.
#   lightning fit -c conf/av1.yaml -c conf/experiments/attached_scores.yaml
model:
  init_args:
    model:
      init_args:
        detach_scores: false
