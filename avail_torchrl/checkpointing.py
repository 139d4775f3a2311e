"""Atomic checkpoints for runs that last days.

A checkpoint is a folder ``checkpoints/step_<N>/`` holding ``state.pt`` (modules,
optimizers, counters, RNG states: anything :func:`torch.save` takes) and one
``buffers/<name>/`` folder per replay buffer (TorchRL's ``ReplayBuffer.dumps``: storage,
sampler, writer). It is written under a temporary name, flushed, and renamed into place;
``checkpoints/latest`` is then replaced atomically to point at it. A process killed at
any instant (SIGKILL included) therefore leaves the previous complete checkpoint usable.
"""

from __future__ import annotations

import os
import random
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.data import ReplayBuffer

STATE_FILE = "state.pt"
LATEST = "latest"


def rng_state() -> dict:
    """The RNG states of Python, NumPy and torch."""
    return {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
    }


def set_rng_state(state: Mapping) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])


def _fsync_tree(path: Path) -> None:
    for p in sorted(path.rglob("*")):
        if p.is_file():
            with open(p, "rb") as f:
                os.fsync(f.fileno())
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class CheckpointManager:
    """Writes and finds atomic checkpoints under ``run_dir/checkpoints``.

    Args:
        run_dir: the run's folder.
        keep: how many complete checkpoints to keep (older ones are deleted after a new
            one is in place).

    Example:
        >>> mgr = CheckpointManager("runs/demo")  # doctest: +SKIP
        >>> mgr.save(1000, {"policy": policy.state_dict()}, {"b0": rb})  # doctest: +SKIP
        >>> state = mgr.load(mgr.latest(), {"b0": rb})  # doctest: +SKIP
    """

    def __init__(self, run_dir: str | os.PathLike, keep: int = 1) -> None:
        self.root = Path(run_dir) / "checkpoints"
        self.root.mkdir(parents=True, exist_ok=True)
        self.keep = max(1, keep)

    def save(
        self, step: int, state: Mapping[str, Any], buffers: Mapping[str, ReplayBuffer] = {}
    ) -> Path:
        final = self.root / f"step_{step:010d}"
        tmp = self.root / f".tmp_step_{step:010d}_{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        torch.save(dict(state), tmp / STATE_FILE)
        for name, rb in buffers.items():
            (tmp / "buffers").mkdir(exist_ok=True)
            rb.dumps(tmp / "buffers" / name)
        _fsync_tree(tmp)
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        link_tmp = self.root / f".{LATEST}.tmp"
        link_tmp.write_text(final.name)
        os.replace(link_tmp, self.root / LATEST)
        self._prune()
        return final

    def latest(self) -> Path | None:
        """The newest complete checkpoint, or ``None``."""
        pointer = self.root / LATEST
        if pointer.is_file():
            path = self.root / pointer.read_text().strip()
            if (path / STATE_FILE).is_file():
                return path
        done = sorted(p for p in self.root.glob("step_*") if (p / STATE_FILE).is_file())
        return done[-1] if done else None

    def load(
        self, path: str | os.PathLike, buffers: Mapping[str, ReplayBuffer] = {}
    ) -> dict[str, Any]:
        """Load ``state.pt`` and fill ``buffers`` in place from a checkpoint folder."""
        path = Path(path)
        state = torch.load(path / STATE_FILE, weights_only=False)
        for name, rb in buffers.items():
            rb.loads(path / "buffers" / name)
        return state

    def _prune(self) -> None:
        for p in self.root.glob(".tmp_step_*"):
            shutil.rmtree(p, ignore_errors=True)
        done = sorted(p for p in self.root.glob("step_*") if (p / STATE_FILE).is_file())
        for p in done[: -self.keep]:
            shutil.rmtree(p, ignore_errors=True)
