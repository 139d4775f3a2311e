"""avail_torchrl.transforms."""
