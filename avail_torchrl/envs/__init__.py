"""avail_torchrl.envs."""
