# Paper scale (GPU): ValvePickup-v0, 16-DoF hand, two 84x84 cameras + 29-D proprioception.
# Defaults follow the paper's appendix tables (Shared RL / Classifier Hyperparameters).
method: avail            # avail | sac_vice | sac_sparse | forward_backward | r3l
milestone_reward: vice   # vice (paper) | ground_truth (ablation: the env's success flags)
seed: 0
device: auto             # auto: cuda when available
run_dir: null            # default runs/<profile>_<method>_<predictor>_s<seed>
env:
  id: avail_torchrl/ValvePickup-v0
  pixels: true
  image_size: 84
  privileged_state: false   # true: append the valve pose to `state` (state-only ablations)
  kwargs: {}                # more gymnasium.make arguments
  safety:                   # ActionSafety in the chain: bounds and per-step rate limit
    low: -1.0
    high: 1.0
    max_delta: null         # e.g. 0.25 on a real robot
milestones:
  dir: null                 # a milestone-set folder; null: capture from the simulated env
  n: 300                    # examples per milestone when captured (appendix: 300)
  n_labelled: 300           # extra oracle-labelled states for the task predictor
  state_indices: null       # state entries the classifiers and predictor read (null: all);
                            # snapshots are static poses: leave velocities out
task_predictor:
  kind: learned             # learned | naive | oracle
  sample: false             # argmax (paper) or sample p(z|s)
  steps: 2000
  batch_size: 256
  lr: 3.0e-4
collector:
  total_frames: 500000
  init_random_frames: 5000
  frames_per_batch: 1       # paper Algorithm 1: update after every environment step
buffer:
  capacity: 500000          # per milestone
  storage: compact          # compact (on disk, frames stored once) | memmap | tensor (RAM)
  batch_size: 256
droq:
  utd: 20                   # critic/actor updates per environment step (DroQ: G=20; may be fractional)
  dropout: 0.01             # DroQ default (NOTES)
  num_augmentations: 2      # M (DrQ)
  num_target_augmentations: 2   # L (DrQ)
  feature_dim: 50           # DrQ projection after the paper's convolutions
  num_cells: [256, 256]
  lr: 3.0e-4
  gamma: 0.99
  tau: 0.005
  alpha_init: 1.0
vice:
  reward: log_p             # log_p (paper) | logit | p
  steps_per_iter: 1         # classifier steps per environment step (paper: 1; may be fractional)
  batch_size: 256
  lr: 3.0e-4
  mixup_alpha: 10.0
  label_smoothing: 0.1
  use_state: true           # classifiers see the proprioceptive state too
  num_cells: [512, 512, 512]
  dropout: 0.5
r3l:
  rnd_lr: 3.0e-4
  rnd_dim: 64
eval:
  every: 25000              # environment steps between policy snapshots for evaluation
  episodes: 10              # per milestone and snapshot (EARL deployed-policy protocol)
  at_end: false             # evaluate the snapshots when training ends
  task_steps: 300           # steps of a whole-task episode, for every method alike (3 x T)
checkpoint:
  every: 10000              # environment steps between atomic checkpoints
logger:
  wandb: offline            # offline | online | disabled
  project: avail-torchrl
  log_every: 1000
  progress: true
