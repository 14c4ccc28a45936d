# Table I row: 1, one-stage (M2A_e and A2A only). Use on top of a dataset config:
#   lightning fit -c conf/av1.yaml -c conf/ablation/one_stage.yaml
model:
  init_args:
    model:
      init_args:
        use_m2a_e: true
        use_a2a: true
        use_m2a_s: false
        use_m2a_m: false
