"""Replay data for AVAIL: one buffer per milestone (the paper's B_z)."""

from avail_torchrl.data.milestone_buffers import MilestoneReplayBuffers, make_storage

__all__ = ["MilestoneReplayBuffers", "make_storage"]
