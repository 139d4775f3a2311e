"""Replay data for AVAIL: one buffer per milestone (the paper's B_z), frames stored once."""

from avail_torchrl.data.compact import (
    CompactPixelStorage,
    CompactRandomSampler,
    make_compact_storage,
    storage_nbytes,
)
from avail_torchrl.data.milestone_buffers import MilestoneReplayBuffers, make_storage

__all__ = [
    "CompactPixelStorage",
    "CompactRandomSampler",
    "MilestoneReplayBuffers",
    "make_compact_storage",
    "make_storage",
    "storage_nbytes",
]
