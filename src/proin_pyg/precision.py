"""Float32 matrix-product precision as a Lightning callback (settable from the YAML configs).

``torch.set_float32_matmul_precision`` is process-wide; this callback sets it when fitting,
validating, testing or predicting starts, so a run's config states it. ``"highest"`` (PyTorch's
default) keeps full float32 products; ``"high"`` allows TF32 on NVIDIA GPUs; ``"medium"`` also
allows bfloat16 products with float32 accumulation, which oneDNN runs on CPUs with AMX: the
elementwise work stays float32, unlike ``bf16-mixed`` autocast (docs/choices.md, bench/README.md).
"""
from __future__ import annotations

import lightning.pytorch as pl
import torch

PRECISIONS = ("highest", "high", "medium")


class MatmulPrecision(pl.Callback):
    """Set ``torch.set_float32_matmul_precision(precision)`` at the start of each stage.

    Args:
        precision: ``"highest"``, ``"high"`` or ``"medium"``.
    """

    def __init__(self, precision: str = "highest") -> None:
        if precision not in PRECISIONS:
            raise ValueError(f"matmul precision {precision!r}: choose one of {PRECISIONS}")
        self.precision = precision

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        torch.set_float32_matmul_precision(self.precision)
