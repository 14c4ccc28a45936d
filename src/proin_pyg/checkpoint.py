"""Deprecated: renamed :mod:`proin_pyg.checkpoint_files` (reading saved checkpoint files), so that
the name is not taken for activation checkpointing or for saving (:mod:`proin_pyg.checkpoint_io`).
The old names stay importable from here, with a ``DeprecationWarning``."""
from __future__ import annotations

import warnings

from proin_pyg.checkpoint_files import CheckpointError, read_checkpoint, weights_mismatch

__all__ = ["CheckpointError", "read_checkpoint", "weights_mismatch"]

warnings.warn("proin_pyg.checkpoint is renamed proin_pyg.checkpoint_files (reading saved checkpoint files); "
              "import from there", DeprecationWarning, stacklevel=2)
