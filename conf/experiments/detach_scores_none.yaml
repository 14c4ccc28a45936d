# Issue 26, arm "none" of the score head's gradient: eq:cls's gradients reach the trajectory MLPs and the trunk through both inputs of the score head (the paper's silence read literally).
# docs/choices.md ("scores"); bench/results/issue26-3k/README.md.
#   lightning fit -c conf/av1.yaml -c conf/experiments/detach_scores_none.yaml
model:
  init_args:
    model:
      init_args:
        detach_scores: none
