# Shipped checkpoint, stage 1: pretrain on the rigid synthetic world (the paper's RELLIS-3D stage).
# Produced by: .venv/bin/python benchmarks/train.py --produce-checkpoint  (see docs/training.md)
seed: 0
device: auto
threads: 1            # the machine is shared: one thread is faster than two contending ones
out_dir: runs/ship_pretrain
grid: {resolution: 0.1, size: 128}
data:
  train: [data/ship/rigid]
  val_fraction: 0.2
  horizon: 2.0
  image_size: [96, 160]
  batch_size: 4
  augment: true
model:
  robot: marv
  encoder:
    pretrained: true           # ImageNet EfficientNet-Lite0 trunk shipped in the wheel
    fuse_channels: 64
    feature_channels: 32
    depth_min: 1.0
    depth_max: 10.0
    depth_step: 0.5
    bev_width: 32
    head_width: 32
loss: {lambda_g: 1.0, lambda_d: 0.01, traj_weight: 0.0}
optim: {lr: 2.0e-3, weight_decay: 1.0e-4, epochs: 3, scheduler: cosine, warmup_steps: 10}
log: {every_steps: 10, progress: true}
