# The shipped checkpoint: one stage on many short drives in rigid, vegetation and mixed worlds, every
# frame labelled. Produced by: .venv/bin/python benchmarks/train.py --produce-checkpoint (docs/training.md)
seed: 0
device: auto
out_dir: runs/ship
grid: {resolution: 0.1, size: 128}
data:
  train: [data/ship/train]
  val: [data/ship/val]
  horizon: 4.0
  image_size: [96, 160]
  batch_size: 8
  augment: true
  feature_cache: true        # the trunk is frozen: its features are computed once per image and variant
  augment_variants: 4
model:
  robot: marv
  encoder:
    pretrained: true           # ImageNet EfficientNet-Lite0 trunk shipped in the wheel
    freeze_backbone: true
    fuse_channels: 64
    feature_channels: 32
    depth_min: 1.0
    depth_max: 10.0
    depth_step: 0.5
    bev_width: 32
    head_width: 32
    zero_init_heads: true      # start from flat ground at the robot's level (height_init: the trainer's default)
    height_diff_init: 0.01
    lift_upsample: 4           # one frustum ray per 4 px (docs/encoder.md)
# L_t on the fitted labels + L_g from lidar + L_f at the robot's ground contacts + L_depth (lidar points
# supervise the depth distributions); L_tau is off (it costs physics per step; the labels carry it)
loss: {lambda_g: 1.0, lambda_d: 0.01, terrain_weight: 1.0, traj_weight: 0.0, footprint_weight: 1.0, depth_weight: 1.0}
optim: {lr: 1.0e-3, weight_decay: 1.0e-4, epochs: 1000, max_steps: 1500, scheduler: cosine, warmup_steps: 50}
log: {every_steps: 20, checkpoint_every_steps: 100, progress: true}
