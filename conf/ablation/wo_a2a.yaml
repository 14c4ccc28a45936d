# Table I row: 4, w/o A2A. Use on top of a dataset config:
#   lightning fit -c conf/av1.yaml -c conf/ablation/wo_a2a.yaml
model:
  init_args:
    model:
      init_args:
        use_m2a_e: true
        use_a2a: false
        use_m2a_s: true
        use_m2a_m: true
