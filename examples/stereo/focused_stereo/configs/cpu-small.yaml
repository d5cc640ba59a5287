# A laptop-sized run of the paper's experiment on FlyingShapes (procedural scenes, no download):
# a narrow DispFullNet trained for a few minutes on 2 CPU cores (1000 steps took 235-521 s on
# one thread of a 2-core machine that other jobs shared). It is a short run, not a converged
# model: measured at 1000 steps, the validation EPE (1.86 px) was still that of predicting the
# mean disparity (1.87 px). Used by `focused-stereo demo` with its own budget overrides.
data:
  dataset: flying-shapes
  train_split: train
  val_split: test
  size: [64, 128]
  length: 4096
  val_length: 32
  max_disparity: 16.0
  difficulty: medium
  crop: null
  photometric: false
model:
  name: dispfullnet
  width: 0.125
  max_displacement: 8
loss:
  name: focused-l1
  prior: power
  gamma: 1.0
  k: 4.0
  a: 5.0
  weight_schedule:
    - [0, [0.32, 0.16, 0.08, 0.04, 0.02, 0.01, 0.005]]
    - [300, [0.5, 0.32, 0.16, 0.08, 0.04, 0.0, 0.0]]
    - [600, [1.0, 0.5, 0.25, 0.0, 0.0, 0.0, 0.0]]
optim:
  lr: 1.0e-3
  betas: [0.9, 0.999]
  weight_decay: 0.0
  milestones: [600, 800]
  gamma: 0.5
train:
  batch_size: 8
  iterations: 1000
  seed: 0
  device: auto
  amp: false
  channels_last: false
  workers: 0
  log_every: 25
  val_every: 250
  val_batch_size: 8
  ckpt_every: 250
  keep_checkpoints: 0
  init_from: null
