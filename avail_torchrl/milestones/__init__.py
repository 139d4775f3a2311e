"""Milestone sets: the folder format a user writes by hand (see :mod:`.format`)."""

from avail_torchrl.milestones.format import (
    Milestone,
    MilestoneGraph,
    MilestoneSet,
    MilestoneSetError,
    load_milestone_set,
    write_milestone_set,
)

__all__ = [
    "Milestone",
    "MilestoneGraph",
    "MilestoneSet",
    "MilestoneSetError",
    "load_milestone_set",
    "write_milestone_set",
]
