{
 "seed_everything": 2,
 "test_after_fit": true,
 "trainer": {
  "default_root_dir": "/work/main/runs/issue16-3k/ensemble/seed2",
  "logger": {
   "class_path": "lightning.pytorch.loggers.CSVLogger",
   "init_args": {
    "save_dir": "/work/main/runs/issue16-3k/ensemble/seed2",
    "name": "logs"
   }
  },
  "callbacks": [
   {
    "class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
    "init_args": {
     "dirpath": "/work/main/runs/issue16-3k/ensemble/seed2/checkpoints",
     "save_last": true,
     "save_top_k": 0
    }
   }
  ]
 },
 "model": {
  "init_args": {
   "metrics_dir": "/work/main/runs/issue16-3k/ensemble/seed2"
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
