# A laptop-sized run of the paper's experiment on FlyingShapes (procedural scenes, no download):
# a narrow DispFullNet (width 0.25) on 64x128 scenes with disparities up to 40 px. It is the
# pretraining phase of the default CPU budget of `focused-stereo demo` (focused_stereo.reproduce,
# CpuBudget), which takes its model, data, optimiser and loss weights from here and re-times the
# learning-rate milestones and the weight schedule (60 % and 85 % of its steps: 1380 and 1955 of
# 2300). A short run, far from converged; measured times and results are in BENCHMARKS.md.
data:
  dataset: flying-shapes
  train_split: train
  val_split: null           # the dataset's own: FlyingShapes' "val" scenes, not the test's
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
  # The two coarsest scales (1x2 and 2x4 cells at 64x128) get no weight.
  weight_schedule:
    - [0, [1.0, 0.5, 0.25, 0.125, 0.0625, 0.0, 0.0]]
    - [1380, [1.0, 0.25, 0.0, 0.0, 0.0, 0.0, 0.0]]
optim:
  lr: 1.0e-3
  betas: [0.9, 0.999]
  weight_decay: 0.0
  milestones: [1380, 1955]
  lr_decay: 0.5
  clip_grad_norm: 25.0      # about the typical norm early on: cuts only the spikes of lr 1e-3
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
