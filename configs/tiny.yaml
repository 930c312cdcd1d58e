# A tiny model for tests and smoke runs: 128x128 frames, a 10-layer ResNet, a 32-pixel refiner crop.
seed: 0
model:
  backbone: resnet10t
  frame_size: [128, 128]
  coarse_downsample: 2
  neck_channels: 16
  head_channels: 16
  sigma: 1.0
  refine: true
  refine_crop: 32
  refine_channels: [8, 16, 32]
  refine_stride: 2
  refine_sigma: 1.0
  hint_sigma_px: 2.0
data:
  val_fraction: 0.2
  num_workers: 0
train:
  epochs: 2
  batch_size: 8
  lr: 3.0e-3
  warmup_epochs: 0.0
  precision: "32"
  channels_last: false
  threads: 2
  refine_jitter_px: 3.0
  refine_jitter_max_px: 10.0
  log_every: 1
