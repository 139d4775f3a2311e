"""A small valid milestone set for the milestone tests."""

import numpy as np

from avail_torchrl.milestones import Milestone, MilestoneGraph

GRAPH = MilestoneGraph(
    (Milestone("reach", "grasp"), Milestone("grasp", "lift", 50), Milestone("lift", "reach"))
)


def make_examples(n=5, size=12, state_dim=4, seed=0):
    rng = np.random.default_rng(seed)
    return {
        name: {
            "cam0": rng.integers(0, 256, (n + z, size, size, 3), dtype=np.uint8),
            "cam1": rng.integers(0, 256, (n + z, size, size, 3), dtype=np.uint8),
            "state": rng.normal(size=(n + z, state_dim)).astype(np.float32),
        }
        for z, name in enumerate(GRAPH.names)
    }
