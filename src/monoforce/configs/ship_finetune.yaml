# Shipped checkpoint, stage 2: fine-tune on the vegetation world from stage 1's best model
# (the paper's RobinGas stage). Model selection by validation L = L_t + lambda_g L_g.
seed: 0
device: auto
threads: 1            # the machine is shared: one thread is faster than two contending ones
out_dir: runs/ship_finetune
init_from: runs/ship_pretrain/best.pt
grid: {resolution: 0.1, size: 128}
data:
  train: [data/ship/vegetation]
  val_fraction: 0.2
  horizon: 2.0
  image_size: [96, 160]
  batch_size: 4
  augment: true
model:
  robot: marv
  encoder:
    pretrained: true
    fuse_channels: 64
    feature_channels: 32
    depth_min: 1.0
    depth_max: 10.0
    depth_step: 0.5
    bev_width: 32
    head_width: 32
# L_t where fit-terrain labels exist, L_g from lidar, and the end-to-end trajectory loss through the
# physics on one 1 s chunk per sample (paper: 1 s chunks), which is what sees the support under vegetation
loss: {lambda_g: 1.0, lambda_d: 0.01, traj_weight: 0.1, traj_chunk: 1.0, traj_max_chunks: 1}
optim: {lr: 5.0e-4, weight_decay: 1.0e-4, epochs: 2, scheduler: cosine, warmup_steps: 5}
log: {every_steps: 10, progress: true}
