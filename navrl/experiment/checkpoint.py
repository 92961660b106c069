"""Checkpoint files: written atomically, read back with `torch.load(weights_only=True)`, checked for origin.

A checkpoint is a dict of tensors and plain Python values with a `format`/`version`/`kind` header, so a
truncated, corrupted or foreign file is refused with a clear message instead of a pickle error or silent misuse.
"""

from __future__ import annotations

import os
import random
from pathlib import Path

import torch

FORMAT = "navrl-checkpoint"
VERSION = 1


class CheckpointError(ValueError):
    """A file that is not a (compatible, intact) navrl checkpoint of the expected kind."""


def save_checkpoint(path: str | Path, payload: dict, kind: str) -> Path:
    """Write `payload` under a header, atomically: a temp file in the same folder, fsync, then rename (a failed
    write removes its temp file and leaves the previous file at `path` as it was)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    obj = {"format": FORMAT, "version": VERSION, "kind": kind, **payload}
    try:
        with open(tmp, "wb") as fh:
            torch.save(obj, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:  # disk full, permissions, interrupted: the previous file at `path` is untouched
        tmp.unlink(missing_ok=True)
        raise
    return path


def load_checkpoint(path: str | Path, kind: str | tuple[str, ...] | None = None, map_location="cpu") -> dict:
    """Read a checkpoint with `weights_only=True` and check its header (and kind, if given)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        obj = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # truncated zip, random bytes, or a pickle holding arbitrary objects
        raise CheckpointError(f"{path} is not a readable navrl checkpoint (corrupted or foreign file): {e}") from e
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise CheckpointError(f"{path} is a torch file but not a navrl checkpoint")
    if int(obj.get("version", -1)) > VERSION:
        raise CheckpointError(f"{path} was written by a newer navrl (format version {obj['version']})")
    kinds = (kind,) if isinstance(kind, str) else kind
    if kinds is not None and obj.get("kind") not in kinds:
        raise CheckpointError(f"{path} holds a '{obj.get('kind')}' checkpoint, expected {' or '.join(kinds)}")
    return obj


def rng_state() -> dict:
    """Global RNG states (torch CPU, CUDA if used, Python) in a weights_only-loadable form."""
    state = {"torch": torch.get_rng_state(), "python": random.getstate()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
