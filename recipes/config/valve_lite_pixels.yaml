# CPU, small images: ValvePickupLite-v0 from two 48x48 cameras + proprioception (the paper's
# pixel setting at CPU scale; batch and UTD reduced for 2 cores, see bench/updates.py).
defaults: valve
device: cpu
env:
  id: avail_torchrl/ValvePickupLite-v0
  pixels: true
  image_size: 48
milestones:
  state_indices: [0, 1, 2, 3, 4]   # gripper position and fingers, not its velocity (static snapshots)
collector:
  total_frames: 30000
  init_random_frames: 2000
  frames_per_batch: 10
buffer:
  capacity: 50000
  batch_size: 128           # deviation from 256: CPU budget (NOTES compute table)
droq:
  utd: 2
  num_augmentations: 1
  num_target_augmentations: 1
vice:
  batch_size: 128
task_predictor:
  steps: 500
eval:
  every: 10000
  episodes: 5
checkpoint:
  every: 5000
