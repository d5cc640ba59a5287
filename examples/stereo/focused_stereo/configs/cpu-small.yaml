# A laptop-sized run of the paper's experiment on FlyingShapes (procedural scenes, no download):
# a narrow DispFullNet (width 0.25) on 64x128 scenes with disparities up to 40 px, with the
# model, data and optimiser of the pretraining phase of `focused-stereo demo` (which adds its own
# step counts and fine-tuning overrides, see focused_stereo.reproduce.CPU_BUDGETS). Measured on
# one thread of a 2-core machine: 2300 steps took 356 s (the demo's pretraining, without the
# validations this preset adds every 500 steps); an L1 baseline trained so reached a test EPE of
# 2.66 px (1px error 55 %, 3px error 26 %) on 32 held-out scenes. A short run, far from converged.
data:
  dataset: flying-shapes
  train_split: train
  val_split: test
  size: [64, 128]
  length: 16384
  val_length: 32
  val_limit: 8
  max_disparity: 40.0
  difficulty: medium
  crop: null
  photometric: false
model:
  name: dispfullnet
  width: 0.25
  max_displacement: 12
loss:
  name: focused-l1
  prior: power
  gamma: 1.0
  k: 4.0
  a: 5.0
  weight_schedule:
    - [0, [1.0, 0.5, 0.25, 0.125, 0.0625, 0.0, 0.0]]
    - [1380, [1.0, 0.25, 0.0, 0.0, 0.0, 0.0, 0.0]]
optim:
  lr: 1.0e-3
  betas: [0.9, 0.999]
  weight_decay: 0.0
  milestones: [1380, 1955]
  gamma: 0.5
  clip_grad_norm: 25.0
train:
  batch_size: 8
  iterations: 2300
  seed: 0
  device: auto
  amp: false
  channels_last: false
  workers: 0
  log_every: 25
  val_every: 500
  val_batch_size: 8
  ckpt_every: 500
  keep_checkpoints: 0
  init_from: null
