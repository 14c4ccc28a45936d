# The multi-agent (multi-world) demo on generated AV2-format scenarios (issue 24), an overlay of
# conf/demo.yaml:
#   proin fit -c conf/demo.yaml -c conf/demo_multi.yaml
# Generates data/synthetic/av2_multi on first use (AV2 layout: focal, scored, unscored and fragment
# tracks), trains the joint decoder (mode k of every agent is world k; proin_pyg.nn.joint) with
# the world-level loss (proin_pyg.losses.WorldLoss) on scenes that keep every scored agent, then
# tests on the generated val split: test_metrics.json gets test_avgMinFDE_6, ..., test_actorCR_1
# beside the focal agent's metrics. The comparison with the constant-velocity world
# (ProInModule(ConstantVelocity(future_steps=60), multi_agent=True)) on a small generated set:
# tests/test_demo_multi.py, figures in bench/README.md ("Multi-agent demo").
# Writes runs/demo_multi/.
trainer:
  # 14 epochs, not the single-agent demo's 7: at 7 the joint decoder (seed 0) ends above the
  # constant-velocity world (avgMinFDE_6 11.4 against 7.8 m); at 14 it is under it (bench/README.md)
  max_epochs: 14
  default_root_dir: runs/demo_multi
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args: {save_dir: runs/demo_multi, name: logs}
    - class_path: lightning.pytorch.loggers.TensorBoardLogger
      init_args: {save_dir: runs/demo_multi, name: logs}
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/demo_multi/checkpoints
        monitor: val_avgBrierMinFDE_6
        mode: min
        filename: "epoch{epoch:02d}-wbminfde{val_avgBrierMinFDE_6:.3f}"
        auto_insert_metric_name: false
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {filename: last, save_top_k: 1, dirpath: runs/demo_multi/checkpoints}
    # the world plots once, after the last epoch (every epoch: 15 % of the run; timing.json)
    - class_path: proin_pyg.viz.PlotCallback
      init_args: {every_n_epochs: 0, last_epoch: true, num_scenes: 2}
    - class_path: proin_pyg.io.prediction_writer.SubmissionWriter
      init_args: {format: av2, output: runs/demo_multi/submission/demo_multi.parquet}
    - class_path: proin_pyg.timing.RunTimer  # where the time went: logs/version_N/timing.json
model:
  init_args:
    model:
      init_args:
        joint_worlds: true        # mode k of every agent is world k
        world_layers: 1
    loss:
      class_path: proin_pyg.losses.WorldLoss
      init_args: {margin: 0.2, eta: 2.0, zeta: 8.0, varsigma: 4.0, alpha: 1.0, beta: 0.2}
    multi_agent: true
    # stage 1 on epochs 0-4, stage 2 on 5-13, 3e-4 in the last epoch (about 6 minutes on 2 cores)
    lr_schedule: [[0, 0.003], [13, 0.0003]]
    stage2_start_epoch: 5
data:
  init_args:
    format: av2
    root: data/synthetic/av2_multi
    num_scenes: 500
    predict_split: val            # generated val has futures: the submission can be scored
    dataset_kwargs: {keep_scored: true, scored_margin: 50.0}
