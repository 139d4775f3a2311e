"""Pictures of a run: success curves like the paper's figures, and evaluation videos."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np


def read_scalars(scalars_dir: str | os.PathLike) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Read a TorchRL ``CSVLogger`` scalars folder into ``{name: (steps, values)}``.

    A resumed run logs again the steps between its checkpoint and the kill; the last
    value logged for a step wins.
    """
    out = {}
    root = Path(scalars_dir)
    for path in sorted(root.rglob("*.csv")):
        rows: dict[int, float] = {}
        for line in path.read_text().splitlines():
            parts = line.split(",")
            if len(parts) != 2:
                continue
            try:
                rows[int(float(parts[0]))] = float(parts[1])
            except ValueError:
                continue
        if rows:
            steps = np.array(sorted(rows))
            name = str(path.relative_to(root).with_suffix(""))
            out[name] = (steps, np.array([rows[s] for s in steps]))
    return out


def pyplot():
    """matplotlib's pyplot on the non-interactive Agg backend (no display here or on robots)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, out: str | os.PathLike, dpi: int = 110) -> Path:
    """Save a figure as PNG (creating its folder) and close it."""
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    pyplot().close(fig)
    return out


def plot_curves(
    curves: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    out: str | os.PathLike,
    title: str = "",
    ylabel: str = "success rate",
    spread: Mapping[str, Sequence[float]] | None = None,
    ylim: tuple[float, float] | None = (-0.02, 1.02),
) -> Path:
    """Plot named ``(steps, values)`` curves (optionally with a +-spread band) to a PNG."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for name, (x, y) in curves.items():
        (line,) = ax.plot(x, y, label=name, lw=1.8)
        if spread and name in spread:
            s = np.asarray(spread[name])
            ax.fill_between(
                x, np.asarray(y) - s, np.asarray(y) + s, color=line.get_color(), alpha=0.2
            )
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    if ylim:
        ax.set_ylim(*ylim)
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=10)
    if curves:
        ax.legend(fontsize=8)
    return save_figure(fig, out)


def write_video(frames: np.ndarray, path: str | os.PathLike, fps: int = 8) -> Path:
    """Write ``uint8 (T, H, W, 3)`` RGB frames to an mp4 file (OpenCV, mp4v codec)."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 (T, H, W, 3), got {frames.dtype} {frames.shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise OSError(f"could not open a video writer for {path}")
    for f in frames:
        writer.write(np.ascontiguousarray(f[..., ::-1]))
    writer.release()
    return path
