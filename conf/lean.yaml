# Memory-lean CPU training, an execution overlay added to a dataset config:
#   env $(proin malloc jemalloc) lightning fit -c conf/av1.yaml -c conf/lean.yaml
# Every interaction stage recomputes its per-edge activations in the backward pass in ranges of
# chunk_edges edges (activation checkpointing: same values and gradients, ~10 % more compute).
# With jemalloc or tcmalloc preloaded (`proin malloc`, docs/choices.md) AV1 batch 32 trains on a
# 2-core CPU at ~2x LaneGCN's speed in ~1.9 GB (bench/README.md); with glibc's malloc, ~3.5 GB.
# keep_freed_memory: on a CPU job with glibc's malloc, freed blocks are kept for reuse (mallopt)
# and a tip is printed where jemalloc/tcmalloc is installed; a GPU job is left alone.
execution:
  checkpoint_stages: [a2l, m2a_e, a2a, m2a_s, m2a_m]
  chunk_edges: 32768
  keep_freed_memory: true
