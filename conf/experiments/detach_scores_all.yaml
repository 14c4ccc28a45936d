# Issue 26, arm "all" of the score head's gradient: both inputs detached: eq:cls trains only the score MLP.
# docs/choices.md ("scores"); bench/results/issue26-3k/README.md.
#   lightning fit -c conf/av1.yaml -c conf/experiments/detach_scores_all.yaml
model:
  init_args:
    model:
      init_args:
        detach_scores: all
