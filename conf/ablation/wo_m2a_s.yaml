# Table I row: 3, w/o M2A_s. Use on top of a dataset config:
#   lightning fit -c conf/av1.yaml -c conf/ablation/wo_m2a_s.yaml
model:
  init_args:
    model:
      init_args:
        use_m2a_e: true
        use_a2a: true
        use_m2a_s: false
        use_m2a_m: true
