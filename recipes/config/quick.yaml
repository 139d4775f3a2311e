# A few hundred steps end to end, for tests and the README's first command: every part runs
# (capture, predictor, collector, VICE, DroQ, checkpoint, evaluation, plots); nothing learns.
defaults: valve_lite
milestones:
  n: 20
  n_labelled: 20
task_predictor:
  steps: 50
  batch_size: 64
collector:
  total_frames: 400
  init_random_frames: 100
  frames_per_batch: 20
buffer:
  capacity: 1000
  batch_size: 32
droq:
  utd: 1
vice:
  batch_size: 32
eval:
  every: 200
  episodes: 1
  at_end: true
checkpoint:
  every: 200
logger:
  wandb: offline
  log_every: 100
