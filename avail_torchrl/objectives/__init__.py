"""avail_torchrl.objectives."""
