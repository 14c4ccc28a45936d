#!/usr/bin/env bash
# Training and inference benchmarks on a CUDA device, fp32 then bf16 autocast, the reference and the
# fused network backends side by side (execution.kernels; under 10 minutes).
# Run from the repository root on a machine with a GPU: bash bench/gpu.sh
# Goal: >= 1,000 training scenes/s on one H100 (an AV1 epoch of 205,942 scenes in < 3.5 minutes).
#
# Works on a bare machine that has torch + torch_geometric but not this project installed (src/ is
# put on PYTHONPATH). Real scenes come from $PROIN_SHARED_DATA (default ../shared/data); where that
# folder is missing the presets run on generated scenes of the same size, and the output says so.
# On a lent device machine (../shared does not travel) see bench/README.md, "GPU".
set -euo pipefail
cd "$(dirname "$0")/.."
python -c "import proin_pyg" 2>/dev/null || export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
python - <<'PY'
import torch
assert torch.cuda.is_available(), "bench/gpu.sh needs a CUDA device"
print(torch.cuda.get_device_name(0), "torch", torch.__version__, flush=True)
PY
data="${PROIN_SHARED_DATA:-../shared/data}"
if [ -d "$data/argoverse1" ] && [ -d "$data/argoverse2" ]; then
  scenes=(--real "$data")
else
  echo "bench/gpu.sh: no real samples under $data (set PROIN_SHARED_DATA): generated scenes" >&2
  scenes=()
fi
for batch in 32 128; do
  python bench/model.py --device cuda "${scenes[@]}" --batch "$batch" --iters 10 --kernels reference,fused
  python bench/model.py --device cuda "${scenes[@]}" --batch "$batch" --iters 10 --amp --kernels reference,fused
done
