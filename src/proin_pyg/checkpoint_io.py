"""Checkpoints saved atomically in their own folder: a kill during a save never costs ``last.ckpt``.

Lightning's :class:`~lightning.pytorch.plugins.io.TorchCheckpointIO` writes through fsspec, which
puts a temporary file in ``$TMPDIR`` and then *moves* it onto the checkpoint: where the checkpoint
folder is on another file system, the move is a copy over the old file, so a kill during it leaves
a truncated ``last.ckpt`` (and the whole temporary in ``$TMPDIR``). :class:`AtomicCheckpointIO`
writes the temporary beside the checkpoint instead (:func:`proin_pyg.files.atomic_path`: same
folder, fsync, rename), so the old file stays whole until the new one is complete, and an orphan of
a killed save stays in the checkpoint folder, where the next save removes it.

Every config names it (``trainer.plugins``)::

    trainer:
      plugins:
        - class_path: proin_pyg.checkpoint_io.AtomicCheckpointIO
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Optional

import fsspec
import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from proin_pyg.files import atomic_path, remove_stale_temporaries

__all__ = ["AtomicCheckpointIO"]


class AtomicCheckpointIO(TorchCheckpointIO):
    """:class:`TorchCheckpointIO` whose local saves go through a temporary beside the target.

    Remote paths (``s3://...``) are saved as Lightning does.
    """

    def save_checkpoint(self, checkpoint: dict[str, Any], path: str | os.PathLike[str],
                        storage_options: Optional[Any] = None) -> None:
        """Write ``checkpoint`` to ``path``: ``torch.save`` into ``.tmp-<name>.<host>.<pid>.<hex>``
        in ``path``'s folder, fsync, rename onto ``path``; first the temporaries of earlier,
        killed saves in that folder are removed (those of live processes are kept)."""
        if fsspec.utils.get_protocol(str(path)) != "file":
            super().save_checkpoint(checkpoint, path, storage_options)
            return
        if storage_options is not None:
            raise TypeError(f"{type(self).__name__} takes no storage_options (got {storage_options!r})")
        dest = Path(path)
        dest.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(dest.parent)
        with atomic_path(dest) as tmp, open(tmp, "wb") as handle:
            torch.save(checkpoint, handle)
