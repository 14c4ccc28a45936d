# ProIn on Argoverse 2 (§IV-A): T = 50, F = 60, learnable agent-type embeddings, LaneConv(1, 2, 4, 8),
# Map-Agent interaction layers doubled. Same two-stage schedule as AV1.
# Data: data/argoverse2/{train,val,test}/<scenario_id>/ (see data/README.md).
seed_everything: 2023
trainer:
  max_epochs: 90
  accelerator: auto
  devices: auto
  default_root_dir: runs/av2
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args: {save_dir: runs/av2, name: logs}
    - class_path: lightning.pytorch.loggers.TensorBoardLogger
      init_args: {save_dir: runs/av2, name: logs}
  # checkpoints written through a temporary beside them, then renamed: a kill during a save
  # never costs last.ckpt (proin_pyg.checkpoint_io)
  plugins:
    - class_path: proin_pyg.checkpoint_io.AtomicCheckpointIO
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val_brier_minFDE_6
        mode: min
        filename: "epoch{epoch:02d}-bminfde{val_brier_minFDE_6:.3f}"
        auto_insert_metric_name: false
    # last.ckpt after every epoch (for --ckpt_path last); the callback above keeps the best only
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {filename: last, save_top_k: 1}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: epoch}
    - class_path: proin_pyg.viz.PlotCallback
      init_args: {every_n_epochs: 5, num_scenes: 2}
    - class_path: proin_pyg.io.prediction_writer.SubmissionWriter
      init_args: {format: av2, output: runs/av2/submission/proin_av2.parquet}
# how the network runs, not what it is (proin_pyg.execution.Execution; docs/performance.md)
execution:
  kernels: auto  # fused on CPU, reference (plain PyG layers) elsewhere
  # memory-lean training (same results, ~10 % more compute): add -c conf/lean.yaml
model:
  class_path: proin_pyg.module.ProInModule
  init_args:
    model:
      class_path: proin_pyg.nn.ProIn
      init_args:
        # hist_steps, future_steps, num_modes, lane_attr_dim, num_agent_types, dilations:
        # taken from the data section (proin_pyg.cli links them; set each once, there)
        hidden: 128
        m2a_layers: 2             # Map-Agent layers doubled
        a2a_layers: 1
        a2m_layers: 1
        laneconv_layers: 3
        num_heads: 1              # 8 for the self-ensemble: conf/av2_ensemble.yaml
        zero_init_residual: true  # each M2A/A2A stage starts as the identity (docs/choices.md)
        detach_scores: offsets    # score head on detached offsets, attached mode features (issue 26: docs/choices.md)
    lr_schedule: [[0, 0.001], [32, 0.0001], [34, 0.001], [80, 0.0001]]
    stage2_start_epoch: 34
    supervise: all
data:
  class_path: proin_pyg.data.ScenarioDataModule
  init_args:
    dataset_class: Argoverse2Dataset
    root: data/argoverse2
    batch_size: 32
    num_workers: 4
    process_workers: 4
    train_split: train
    val_split: val
    test_split: val               # the test split has no futures: `lightning test` reports on val
    predict_split: test           # `lightning predict` writes the challenge parquet
    dilations: [1, 2, 4, 8]       # LaneConv(1, 2, 4, 8): the pre_d / suc_d the network is built for
    crop: 100.0
    delta: 6.0
    horizon: 25
    a2a_radius: 100.0
    a2l_radius: 7.0
    num_modes: 6                  # K, also the network's
    flip_p: 0.3
    mask_p: 0.3
