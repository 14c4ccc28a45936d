# ProIn* on Argoverse 1.1: the self-ensemble of §IV-C (the starred rows of Table IV).
# Eight decoders (hydra heads) on one shared trunk, each trained with the losses; at evaluation
# and prediction their 8 x 6 forecasts are clustered by k-means into 6 (proin_pyg.ensemble).
# An overlay of conf/av1.yaml (everything else as there); the run writes to runs/av1_ensemble.
#   lightning fit -c conf/av1.yaml -c conf/av1_ensemble.yaml
#   lightning predict -c conf/av1.yaml -c conf/av1_ensemble.yaml --ckpt_path runs/av1_ensemble/logs/version_0/checkpoints/last.ckpt
trainer:
  default_root_dir: runs/av1_ensemble
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args: {save_dir: runs/av1_ensemble, name: logs}
    - class_path: lightning.pytorch.loggers.TensorBoardLogger
      init_args: {save_dir: runs/av1_ensemble, name: logs}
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
      init_args: {format: av1, output: runs/av1_ensemble/submission/proin_av1_ensemble.h5}
model:
  init_args:
    model:
      init_args:
        num_heads: 8  # the hydra heads of §IV-C
