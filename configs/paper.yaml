# The paper's preset (ToolTipNet, Implementation Details): HRNet-w32 on 512x640 masks, heatmaps at stride 4 decoded
# by soft-argmax, loss 0.1 * L1(coordinates) + 100 * MSE(heatmaps), Adam 1e-4 with cosine annealing, batch 12,
# 100 epochs, random flip and scale. It needs a GPU: about 3 s per mask per training step on 2 CPU cores.
# ImageNet weights: --set train.pretrained=/path/to/hrnet_w32.safetensors (a local file; no hub is used).
seed: 0
model:
  backbone: hrnet_w32
  frame_size: [640, 512]
  coarse_downsample: 1
  neck_channels: 128
  head_channels: 128
  attention: true
  sigma: 2.0
  refine: false
  decode_radius: 0.0  # the paper decodes by a global soft-argmax
data:
  flip_p: 0.5
  scale_p: 0.5
  scale_range: [0.8, 1.25]
  translate_frac: 0.0
  num_workers: 4
train:
  epochs: 100
  batch_size: 12
  lr: 1.0e-4
  min_lr: 0.0
  warmup_epochs: 0.0
  precision: "32"
  channels_last: false
  threads: 2
  coord_weight: 0.1
  heatmap_weight: 100.0
