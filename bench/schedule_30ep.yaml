# The learning-curve schedule (issue 26; bench/results/issue26-3k-curve/README.md): the paper's 90-epoch
# schedule (§IV-A: stage 2 from epoch 34, lr drops at epochs 32 and 80) compressed to 30 epochs at the
# same fractions of the run (34/90 -> 11, 32/90 -> 10, 80/90 -> 27), at the 8-epoch bench's learning
# rate (3e-3, then 3e-4) and its size (batch 16, hidden 64). Resumable like every bench/table.py run.
#   python bench/table.py --rows curve=conf/ablation/full.yaml --av1-3k --with bench/schedule_30ep.yaml \
#       --seeds 0 --out bench/results/issue26-3k-curve
trainer:
  max_epochs: 30
model:
  init_args:
    lr_schedule: [[0, 0.003], [10, 0.0003], [11, 0.003], [27, 0.0003]]
    stage2_start_epoch: 11
    model:
      init_args:
        hidden: 64
data:
  init_args:
    batch_size: 16
    num_workers: 1
    process_workers: 2
