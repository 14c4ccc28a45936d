# Table I row: 5, w/o M2A_e. Use on top of a dataset config:
#   lightning fit -c conf/av1.yaml -c conf/ablation/wo_m2a_e.yaml
model:
  init_args:
    model:
      init_args:
        use_m2a_e: false
        use_a2a: true
        use_m2a_s: true
        use_m2a_m: true
