_instantiator: lightning.pytorch.cli.instantiate_module
a2a_radius: 100.0
a2a_self_loops: false
a2l_radius: 7.0
batch_size: 16
crop: 100.0
dataset_class: Argoverse1Dataset
delta: 6.0
dilations:
- 1
- 2
- 4
ensemble_features: endpoint
flip_p: 0.3
horizon: 25
lr_schedule:
- - 0.0
  - 0.003
- - 10.0
  - 0.0003
- - 11.0
  - 0.003
- - 27.0
  - 0.0003
map_dir: /work/shared/data/argoverse1/map_files
mask_fraction: 0.3
mask_p: 0.3
metrics_dir: /work/wt/exp/bench/results/issue26-3k-curve/curve/seed0
miss_threshold: 2.0
num_modes: 6
num_workers: 1
persistent_workers: false
pin_memory: null
predict_split: null
predict_subset: null
process_workers: 2
processed_root: null
reseed_every_epoch: true
root: /work/main/data/bench/argoverse1-3k
stage2_start_epoch: 11
strict: false
supervise: all
test_plots: 3
test_split: val
test_subset: null
train_split: train
train_subset: null
val_split: val
val_subset: null
weight_decay: 0.0
