{
 "seed_everything": 0,
 "test_after_fit": true,
 "trainer": {
  "default_root_dir": "/work/wt/exp/bench/results/issue26-3k-curve/curve/seed0",
  "logger": {
   "class_path": "lightning.pytorch.loggers.CSVLogger",
   "init_args": {
    "save_dir": "/work/wt/exp/bench/results/issue26-3k-curve/curve/seed0",
    "name": "logs"
   }
  },
  "callbacks": [
   {
    "class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
    "init_args": {
     "dirpath": "/work/wt/exp/bench/results/issue26-3k-curve/curve/seed0/checkpoints",
     "filename": "last",
     "save_top_k": 1
    }
   }
  ]
 },
 "model": {
  "init_args": {
   "metrics_dir": "/work/wt/exp/bench/results/issue26-3k-curve/curve/seed0"
  }
 },
 "data": {
  "init_args": {
   "root": "/work/main/data/bench/argoverse1-3k",
   "predict_split": null,
   "map_dir": "/work/shared/data/argoverse1/map_files"
  }
 }
}
