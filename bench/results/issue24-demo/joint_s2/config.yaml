# lightning.pytorch==2.6.6
seed_everything: 2
trainer:
  accelerator: cpu
  strategy: auto
  devices: 1
  num_nodes: 1
  precision: null
  logger:
  - class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs/demo_multi
      name: logs
      version: null
      prefix: ''
      flush_logs_every_n_steps: 100
  - class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs/demo_multi
      name: logs
      version: null
      log_graph: false
      default_hp_metric: true
      prefix: ''
      sub_dir: null
      comment: ''
      purge_step: null
      max_queue: 10
      flush_secs: 120
      filename_suffix: ''
  callbacks:
  - class_path: lightning.pytorch.callbacks.ModelCheckpoint
    init_args:
      dirpath: runs/demo_multi/checkpoints
      filename: epoch{epoch:02d}-wbminfde{val_avgBrierMinFDE_6:.3f}
      monitor: val_avgBrierMinFDE_6
      verbose: false
      save_last: null
      save_top_k: 1
      save_on_exception: false
      save_weights_only: false
      mode: min
      auto_insert_metric_name: false
      every_n_train_steps: null
      train_time_interval: null
      every_n_epochs: null
      save_on_train_epoch_end: null
      enable_version_counter: true
  - class_path: lightning.pytorch.callbacks.ModelCheckpoint
    init_args:
      dirpath: runs/demo_multi/checkpoints
      filename: last
      monitor: null
      verbose: false
      save_last: null
      save_top_k: 1
      save_on_exception: false
      save_weights_only: false
      mode: min
      auto_insert_metric_name: true
      every_n_train_steps: null
      train_time_interval: null
      every_n_epochs: null
      save_on_train_epoch_end: null
      enable_version_counter: true
  - class_path: proin_pyg.viz.PlotCallback
    init_args:
      every_n_epochs: 1
      num_scenes: 2
      out_dir: null
      last_epoch: false
  - class_path: proin_pyg.io.prediction_writer.SubmissionWriter
    init_args:
      format: av2
      output: runs/demo_multi/submission/demo_multi.parquet
      json_dir: null
  - class_path: proin_pyg.timing.RunTimer
  fast_dev_run: false
  max_epochs: 14
  min_epochs: null
  max_steps: -1
  min_steps: null
  max_time: null
  limit_train_batches: null
  limit_val_batches: null
  limit_test_batches: null
  limit_predict_batches: null
  overfit_batches: 0.0
  val_check_interval: null
  check_val_every_n_epoch: 1
  num_sanity_val_steps: null
  log_every_n_steps: 10
  enable_checkpointing: null
  enable_progress_bar: null
  enable_model_summary: null
  accumulate_grad_batches: 1
  gradient_clip_val: null
  gradient_clip_algorithm: null
  deterministic: null
  benchmark: null
  inference_mode: true
  use_distributed_sampler: true
  profiler: null
  detect_anomaly: false
  barebones: false
  plugins:
  - class_path: proin_pyg.checkpoint_io.AtomicCheckpointIO
  sync_batchnorm: false
  reload_dataloaders_every_n_epochs: 0
  default_root_dir: runs/demo_multi
  enable_autolog_hparams: true
  model_registry: null
model:
  class_path: proin_pyg.module.ProInModule
  init_args:
    model:
      class_path: proin_pyg.nn.ProIn
      init_args:
        hidden: 48
        m2a_layers: 1
        a2a_layers: 1
        a2m_layers: 1
        laneconv_layers: 3
        use_m2a_e: true
        use_a2a: true
        use_m2a_s: true
        use_m2a_m: true
        num_heads: 1
        return_attention: false
        type_dim: 16
        zero_init_residual: true
        detach_scores: offsets
        interaction_layer: null
        joint_worlds: true
        world_layers: 1
    loss:
      class_path: proin_pyg.losses.WorldLoss
      init_args:
        margin: 0.2
        eta: 2.0
        zeta: 8.0
        varsigma: 4.0
        alpha: 1.0
        beta: 0.2
        brier_norm: NK
    lr_schedule:
    - - 0.0
      - 0.003
    - - 13.0
      - 0.0003
    stage2_start_epoch: 5
    supervise: all
    weight_decay: 0.0
    miss_threshold: 2.0
    metrics_dir: null
    reseed_every_epoch: true
    test_plots: 3
    ensemble_features: endpoint
    multi_agent: true
data:
  class_path: proin_pyg.data.generated.GeneratedDataModule
  init_args:
    format: av2
    root: data/synthetic/av2_multi
    num_scenes: 500
    seed: 0
    generate_workers: 2
    test_split: val
    dataset_class: Argoverse1Dataset
    map_dir: null
    batch_size: 16
    num_workers: 1
    train_split: train
    val_split: val
    predict_split: val
    train_subset: null
    val_subset: null
    test_subset: null
    predict_subset: null
    dilations: null
    crop: 100.0
    process_workers: 2
    strict: false
    delta: 6.0
    horizon: 25
    a2a_radius: 100.0
    a2l_radius: 7.0
    num_modes: 6
    flip_p: 0.3
    mask_p: 0.3
    mask_fraction: 0.3
    pin_memory: null
    persistent_workers: false
    processed_root: null
    a2a_self_loops: false
    max_agents: 1000
    max_lane_nodes: 50000
    max_relation_edges: 1000000
    max_nodes: null
    max_edges: null
    dataset_kwargs:
      keep_scored: true
      scored_margin: 50.0
test_after_fit: true
execution:
  kernels: auto
  checkpoint_stages: []
  chunk_edges: 32768
  keep_freed_memory: true
  trim_worker_heap: true
keep_freed_memory: null
ckpt_path: null
weights_only: true
