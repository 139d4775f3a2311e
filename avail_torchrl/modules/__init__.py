"""avail_torchrl.modules."""
