# The CPU preset of sessions 1-5 (the model bundled until session 6): the same two-stage network in the image frame,
# the whole 640x512 mask averaged down 4x to 160x128. configs/cpu.yaml (the gripper frame) replaced it; kept for
# the comparisons in docs/bench-model.md.
seed: 0
model:
  backbone: resnet18
  frame_size: [640, 512]
  coarse_downsample: 4
  neck_channels: 64
  head_channels: 64
  attention: true
  sigma: 1.5
  refine: true
  refine_crop: 64
  refine_channels: [24, 48, 96, 128]
  refine_stride: 2
  refine_sigma: 1.5
  hint_sigma_px: 4.0
  decode_radius: 3.0  # inference: coarse soft-argmax within 3 cells of the peak (sim test median 3.8 -> 3.3 px at epoch 2)
  jaw_head: false  # training-only jaw-coverage head: no gain at 20 epochs (held-out 0.851 -> 0.854 clean, 0.675 -> 0.664 realistic; docs/bench-model.md)
  tip_heatmaps: per_tip  # 'shared' (one map, two modes) cut collapsed misses 92 -> 69 but gained no accuracy (docs/bench-model.md)
data:
  flip_p: 0.5
  scale_p: 0.7
  scale_range: [0.8, 1.25]
  translate_frac: 0.05
  flaw_p: 0.0  # realistic flaws come from a pre-simulated folder (--data DIR --data REALISTIC_DIR): on the fly they cost ~0.1-0.7 s a mask
  num_workers: 1
train:
  epochs: 20
  time_budget_min: 110  # the schedule follows wall time and ends annealed at the budget (machine speed drifts 2x)
  batch_size: 32
  lr: 1.0e-3
  min_lr: 1.0e-6
  warmup_epochs: 0.5
  precision: auto  # bf16-mixed where the CPU has bf16 units (AMX: 3-4x faster steps), else 32 (AVX2: bf16 was 15x slower)
  channels_last: true
  threads: 2
  tip_order: axis  # map 0 = the tip right of the wrist->gripper axis (training/module.py); 'best' let open jaws collapse; 'axis_along' no gain
  order_margin_px: 4.0
  coord_weight: 0.1
  heatmap_weight: 100.0
  refine_coord_weight: 0.1
  refine_heatmap_weight: 100.0
  refine_jitter_px: 6.0
  refine_jitter_max_px: 24.0
