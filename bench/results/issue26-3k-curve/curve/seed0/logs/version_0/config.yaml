# lightning.pytorch==2.6.6
seed_everything: 0
trainer:
  accelerator: auto
  strategy: auto
  devices: auto
  num_nodes: 1
  precision: null
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: /work/wt/exp/bench/results/issue26-3k-curve/curve/seed0
      name: logs
      version: null
      prefix: ''
      flush_logs_every_n_steps: 100
  callbacks:
  - class_path: lightning.pytorch.callbacks.ModelCheckpoint
    init_args:
      dirpath: /work/wt/exp/bench/results/issue26-3k-curve/curve/seed0/checkpoints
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
  fast_dev_run: false
  max_epochs: 30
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
  log_every_n_steps: null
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
  plugins: null
  sync_batchnorm: false
  reload_dataloaders_every_n_epochs: 0
  default_root_dir: /work/wt/exp/bench/results/issue26-3k-curve/curve/seed0
  enable_autolog_hparams: true
  model_registry: null
model:
  class_path: proin_pyg.module.ProInModule
  init_args:
    model:
      class_path: proin_pyg.nn.ProIn
      init_args:
        hidden: 64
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
        checkpoint_stages: []
        chunk_edges: 32768
        kernels: auto
        detach_scores: offsets
    loss: null
    lr_schedule:
    - - 0.0
      - 0.003
    - - 10.0
      - 0.0003
    - - 11.0
      - 0.003
    - - 27.0
      - 0.0003
    stage2_start_epoch: 11
    supervise: all
    weight_decay: 0.0
    miss_threshold: 2.0
    metrics_dir: /work/wt/exp/bench/results/issue26-3k-curve/curve/seed0
    reseed_every_epoch: true
    test_plots: 3
    ensemble_features: endpoint
data:
  class_path: proin_pyg.data.ScenarioDataModule
  init_args:
    dataset_class: Argoverse1Dataset
    root: /work/main/data/bench/argoverse1-3k
    map_dir: /work/shared/data/argoverse1/map_files
    batch_size: 16
    num_workers: 1
    train_split: train
    val_split: val
    test_split: val
    predict_split: null
    train_subset: null
    val_subset: null
    test_subset: null
    predict_subset: null
    dilations:
    - 1
    - 2
    - 4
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
test_after_fit: true
keep_freed_memory: false
ckpt_path: null
weights_only: true
