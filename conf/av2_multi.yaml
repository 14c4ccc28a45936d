# Argoverse 2 multi-agent (multi-world) forecasting, an overlay of conf/av2.yaml (issue 24):
#   proin fit  -c conf/av2.yaml -c conf/av2_multi.yaml
#   proin test -c conf/av2.yaml -c conf/av2_multi.yaml --ckpt_path <checkpoint>
#   proin predict -c conf/av2.yaml -c conf/av2_multi.yaml --ckpt_path <checkpoint>
#     -> runs/av2_multi/submission/proin_av2_multi.parquet: every scored track of each scenario, one
#        probability per world shared by its tracks, worlds ranked with exact ties separated so
#        that av2's reader keeps them aligned (proin_pyg.io.av2_parquet.rank_worlds)
# Mode k of every agent is world k: the joint decoder (mode-mode interaction after M2A_m, one
# world score per scene; proin_pyg.nn.joint), trained with the world-level winner-takes-all
# (proin_pyg.losses.WorldLoss), evaluated with the av2 multi-agent metrics (test_avgMinFDE_6, ...,
# beside the focal agent's), on scenes that keep every scored agent (data keep_scored).
# Equations and their config names: docs/choices.md ("joint decoder").
trainer:
  default_root_dir: runs/av2_multi
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args: {save_dir: runs/av2_multi, name: logs}
    - class_path: lightning.pytorch.loggers.TensorBoardLogger
      init_args: {save_dir: runs/av2_multi, name: logs}
  # checkpoints written through a temporary beside them, then renamed (proin_pyg.checkpoint_io)
  plugins:
    - class_path: proin_pyg.checkpoint_io.AtomicCheckpointIO
  callbacks:
    # the best checkpoint by the multi-agent leaderboard's metric
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val_avgBrierMinFDE_6
        mode: min
        filename: "epoch{epoch:02d}-wbminfde{val_avgBrierMinFDE_6:.3f}"
        auto_insert_metric_name: false
    # last.ckpt after every epoch (for --ckpt_path last); the callback above keeps the best only
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {filename: last, save_top_k: 1}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: epoch}
    - class_path: proin_pyg.viz.PlotCallback
      init_args: {every_n_epochs: 5, num_scenes: 2}
    - class_path: proin_pyg.io.prediction_writer.SubmissionWriter
      init_args: {format: av2, output: runs/av2_multi/submission/proin_av2_multi.parquet}
model:
  class_path: proin_pyg.module.ProInModule
  init_args:
    model:
      class_path: proin_pyg.nn.ProIn
      init_args:
        joint_worlds: true        # mode k of every agent is world k
        world_layers: 1           # layers of the mode-mode interaction (W2W)
    loss:
      class_path: proin_pyg.losses.WorldLoss
      init_args: {margin: 0.2, eta: 2.0, zeta: 8.0, varsigma: 4.0, alpha: 1.0, beta: 0.2}
    multi_agent: true             # test_avgMinADE_6, ..., test_actorCR_1 and their CSV columns
data:
  class_path: proin_pyg.data.ScenarioDataModule
  init_args:
    dataset_kwargs:
      keep_scored: true           # the crop widens to keep every scored agent (+ scored_margin m)
      scored_margin: 50.0
