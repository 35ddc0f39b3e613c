# Stage 1 (paper: pretrain on RELLIS-3D): the rigid synthetic world, geometry-heavy.
# monoforce world generate --out data/world-rigid --scene rigid --sequences 8
# monoforce fit-terrain data/world-rigid
seed: 0
out_dir: runs/pretrain_rigid
data:
  train: [data/world-rigid]
  val_fraction: 0.2
  image_size: [128, 192]
  batch_size: 4
model:
  robot: marv
loss:
  lambda_g: 1.0
  lambda_d: 0.01
optim:
  lr: 1.0e-3
  epochs: 20
