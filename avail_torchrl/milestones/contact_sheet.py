"""A labelled contact sheet of a milestone set, to eyeball the supervision before a long run."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from avail_torchrl.milestones.format import MILESTONE_KEY, MilestoneSet
from avail_torchrl.plotting import pyplot, save_figure


def contact_sheet(
    milestones: MilestoneSet,
    out: str | os.PathLike,
    samples: int = 4,
    seed: int = 0,
    scale: float = 1.2,
) -> Path:
    """Draw ``samples`` random images per milestone and camera into one labelled PNG.

    Rows are milestones (labelled with their image count and next milestone), columns
    are cameras x samples.

    Args:
        milestones: a loaded set.
        out: the PNG to write.
        samples: images per milestone and camera.
        seed: which images are drawn.
        scale: inches per image.

    Returns:
        The path written.
    """
    plt = pyplot()
    rng = np.random.default_rng(seed)
    graph, cams = milestones.graph, milestones.cameras
    n_rows, n_cols = graph.num_milestones, len(cams) * samples
    fig, axes = plt.subplots(
        n_rows, n_cols, figsize=(scale * n_cols, scale * n_rows + 0.6), squeeze=False
    )
    counts = milestones.counts()
    for z, m in enumerate(graph.milestones):
        idx = (milestones.examples[MILESTONE_KEY] == z).nonzero().squeeze(-1).numpy()
        pick = rng.choice(idx, size=min(samples, len(idx)), replace=False)
        for c, cam in enumerate(cams):
            for s in range(samples):
                ax = axes[z, c * samples + s]
                ax.set_xticks([])
                ax.set_yticks([])
                if s < len(pick):
                    ax.imshow(milestones.examples[cam][pick[s]].numpy())
                if z == 0:
                    ax.set_title(cam if s == 0 else "", fontsize=8, loc="left")
        axes[z, 0].set_ylabel(
            f"{z}: {m.name}\n{counts[m.name]} imgs\nnext: {m.next}\nT={m.horizon}", fontsize=7
        )
    fig.suptitle(f"{milestones.root.name}: {graph.num_milestones} milestones", fontsize=9)
    return save_figure(fig, out, dpi=100)
