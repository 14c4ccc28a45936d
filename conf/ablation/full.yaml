# Table I row: 6, ours (full ProIn). Use on top of a dataset config:
#   lightning fit -c conf/av1.yaml -c conf/ablation/full.yaml
model:
  init_args:
    model:
      init_args:
        use_m2a_e: true
        use_a2a: true
        use_m2a_s: true
        use_m2a_m: true
