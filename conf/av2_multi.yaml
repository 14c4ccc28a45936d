# Argoverse 2 multi-agent (multi-world) forecasting, an overlay of conf/av2.yaml (issue 24):
#   proin fit  -c conf/av2.yaml -c conf/av2_multi.yaml
#   proin test -c conf/av2.yaml -c conf/av2_multi.yaml --ckpt_path <checkpoint>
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
