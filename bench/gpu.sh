#!/usr/bin/env bash
# Training and inference benchmarks on a CUDA device, fp32 then bf16 autocast (under 5 minutes).
# Run from the repository root on a machine with a GPU: bash bench/gpu.sh
# Goal: >= 1,000 training scenes/s on one H100 (an AV1 epoch of 205,942 scenes in < 3.5 minutes).
set -euo pipefail
cd "$(dirname "$0")/.."
python - <<'PY'
import torch
assert torch.cuda.is_available(), "bench/gpu.sh needs a CUDA device"
print(torch.cuda.get_device_name(0), "torch", torch.__version__)
PY
for batch in 32 128; do
  python bench/model.py --device cuda --real --batch "$batch" --iters 10
  python bench/model.py --device cuda --real --batch "$batch" --iters 10 --amp
done
