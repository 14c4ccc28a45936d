# The main job on the embedded default: generated AV1-format scenarios (written on first use under
# data/synthetic/av1), a short two-stage schedule, then a test on the generated validation split.
#   proin fit -c conf/demo.yaml
# Writes runs/demo/: checkpoints/, logs/version_*/{metrics.csv, test_metrics.json, plots/*.png}.
seed_everything: 0
test_after_fit: true
trainer:
  max_epochs: 7
  accelerator: cpu
  devices: 1
  default_root_dir: runs/demo
  log_every_n_steps: 10
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args: {save_dir: runs/demo, name: logs}
    - class_path: lightning.pytorch.loggers.TensorBoardLogger
      init_args: {save_dir: runs/demo, name: logs}
  # checkpoints written through a temporary beside them, then renamed: a kill during a save
  # never costs last.ckpt (proin_pyg.checkpoint_io)
  plugins:
    - class_path: proin_pyg.checkpoint_io.AtomicCheckpointIO
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/demo/checkpoints
        monitor: val_brier_minFDE_6
        mode: min
        filename: "epoch{epoch:02d}-bminfde{val_brier_minFDE_6:.3f}"
        auto_insert_metric_name: false
    # last.ckpt after every epoch (for --ckpt_path last); the callback above keeps the best only
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {filename: last, save_top_k: 1, dirpath: runs/demo/checkpoints}
    # the validation plots once, after the last epoch (every epoch: 5 % of the run's CPU; timing.json)
    - class_path: proin_pyg.viz.PlotCallback
      init_args: {every_n_epochs: 0, last_epoch: true, num_scenes: 2}
    # where the time went (generation, processing, epochs, validation, test, plots): printed at
    # the end, written to logs/version_N/timing.json
    - class_path: proin_pyg.timing.RunTimer
# how the network runs, not what it is (proin_pyg.execution.Execution; docs/performance.md)
execution:
  kernels: auto  # fused on CPU, reference (plain PyG layers) elsewhere
  keep_freed_memory: true  # CPU job: glibc keeps freed blocks for reuse (same values, 17 % less time an epoch)
  # memory-lean training (same results, ~10 % more compute): add -c conf/lean.yaml
model:
  class_path: proin_pyg.module.ProInModule
  init_args:
    model:
      class_path: proin_pyg.nn.ProIn
      init_args:
        # hist_steps, future_steps, num_modes, lane_attr_dim, num_agent_types, dilations:
        # taken from the data section (proin_pyg.cli links them; set each once, there)
        hidden: 48      # the demo's size, with 7 epochs: under 5 minutes on 2 cores (docs/choices.md, Demo)
        zero_init_residual: true  # each M2A/A2A stage starts as the identity (docs/choices.md)
        detach_scores: offsets    # score head on detached offsets, attached mode features (issue 26: docs/choices.md)
    # the paper's two stages, compressed: stage 1 on epochs 0-2, stage 2 on 3-6; with ~440 steps in
    # all (not the paper's ~500k) a higher learning rate, 3e-3, then 3e-4 for the last epoch
    lr_schedule: [[0, 0.003], [6, 0.0003]]
    stage2_start_epoch: 3
data:
  class_path: proin_pyg.data.generated.GeneratedDataModule
  init_args:
    format: av1
    root: data/synthetic/av1
    num_scenes: 1250
    seed: 0
    generate_workers: 2   # capped by the usable CPUs; the files do not depend on it
    process_workers: 2
    batch_size: 16
    num_workers: 1
    test_split: val
    predict_split: test_obs
