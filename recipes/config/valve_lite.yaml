# CPU, low-dimensional state: ValvePickupLite-v0 with proprioception + the valve's pose
# (as MTRF's state-based runs). An ABLATION of the paper's pixel setting: the classifiers and
# policies read `state` only; milestone images are still captured, for the contact sheet.
defaults: valve
device: cpu
env:
  id: avail_torchrl/ValvePickupLite-v0
  pixels: false
  image_size: 48
  privileged_state: true
milestones:
  # gripper position, finger openings, valve position (entries 0-4, 8-10). Left out: the
  # gripper velocity (5-7; the snapshots are static, so velocity alone tells them from the
  # agent's experience) and the valve quaternion (11-14; the snapshots show it upright at
  # any yaw, the agent tips it: the classifiers then key on tilt, not on the milestone)
  state_indices: [0, 1, 2, 3, 4, 8, 9, 10]
collector:
  total_frames: 60000
  init_random_frames: 2000
  frames_per_batch: 10
buffer:
  capacity: 100000
  batch_size: 128           # deviation from 256: an update costs ~batch x width^2 FLOPs on one core
droq:
  utd: 2                    # deviation from DroQ's 20: ~20 env steps/s on one core (bench/updates.py)
  num_augmentations: 1
  num_target_augmentations: 1
vice:
  batch_size: 128           # deviation from 256, as buffer.batch_size
  steps_per_iter: 0.5       # deviation from 1: a classifier step every other env step (CPU)
  use_state: true
  num_cells: [256, 256]     # deviation from the paper's 3 x FC(512): state inputs are small
task_predictor:
  steps: 1000
eval:
  every: 10000
  episodes: 10
checkpoint:
  every: 5000
