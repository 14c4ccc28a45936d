"""Reading saved checkpoint files (``.ckpt``) without running code from them, with errors that name
the file. (Saving them: :mod:`proin_pyg.checkpoint_io`; activation checkpointing, recomputing
activations in the backward pass, is the ``checkpoint_stages`` execution option (:mod:`proin_pyg.execution`) and unrelated.)

Checkpoints are read with ``torch.load(weights_only=True)``: only tensors and plain values
(dicts, lists, numbers, strings, ...) are unpickled, so a file carrying a pickled payload is
refused before anything of it runs. Every checkpoint the project writes (Lightning's
``ModelCheckpoint`` / ``Trainer.save_checkpoint`` with the module's hyper-parameters, optimizer,
scheduler, loop and callback states) holds nothing else, so no extra safe types are registered.
``proin`` / ``lightning fit|validate|test|predict --ckpt_path`` load with ``weights_only=True``
too (Lightning 2.6 reads the file with ``weights_only=True`` while parsing the command line;
:class:`proin_pyg.cli.ProInCLI` checks it first with :func:`read_checkpoint` and sets the
``--weights_only`` default of the trainer methods to true).
"""
from __future__ import annotations

import os
import pickle
import zipfile
from typing import Any

import torch


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: refused, unreadable or not of the expected layout."""


def read_checkpoint(path: str | os.PathLike[str], map_location: Any = "cpu",
                    require: tuple[str, ...] = ("state_dict",)) -> dict[str, Any]:
    """``torch.load(path, weights_only=True)`` of a Lightning checkpoint holding ``require`` keys.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: naming ``path`` and what is wrong (objects other than tensors and plain
            values, truncated or corrupted file, not a dict, missing entries).
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: checkpoint not found")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        lines = [line.strip() for line in str(err).splitlines() if line.strip()] or [type(err).__name__]
        first = next((line for line in lines if "Unsupported global" in line or "WeightsUnpickler" in line),
                     lines[0])
        raise CheckpointError(
            f"{path}: refused: the checkpoint holds objects other than tensors and plain values, "
            f"which could run code when loaded (torch.load weights_only=True said: {first}). "
            "Load only checkpoints written by proin_pyg from sources you trust.") from err
    except (EOFError, RuntimeError, zipfile.BadZipFile, ValueError, OSError, KeyError) as err:
        raise CheckpointError(f"{path}: not a readable checkpoint (truncated or corrupted file?): "
                              f"{type(err).__name__}: {err}") from err
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path}: not a Lightning checkpoint (a {type(ckpt).__name__}, not a dict)")
    missing = [key for key in require if key not in ckpt]
    if missing:
        raise CheckpointError(f"{path}: not a usable checkpoint: missing {', '.join(map(repr, missing))}")
    return ckpt


def weights_mismatch(expected: dict[str, Any], saved: dict[str, Any]) -> str:
    """One line on how the ``saved`` state dict differs from the ``expected`` one (shapes and keys),
    instead of Lightning's one line per tensor: counts, and the first of each kind by name.

    Args:
        expected: the state dict of the module built here; saved: the checkpoint's.
    """
    shapes = [k for k in expected if k in saved and hasattr(saved[k], "shape")
              and tuple(saved[k].shape) != tuple(expected[k].shape)]
    missing = [k for k in expected if k not in saved]
    unexpected = [k for k in saved if k not in expected]
    parts = []
    if shapes:
        k = shapes[0]
        parts.append(f"{len(shapes)} tensors of another shape (first {k}: checkpoint "
                     f"{list(saved[k].shape)}, here {list(expected[k].shape)})")
    if missing:
        parts.append(f"{len(missing)} missing (first {missing[0]})")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected (first {unexpected[0]})")
    return "; ".join(parts) or "the tensors do not fit"
