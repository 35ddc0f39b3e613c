# monoforce train default: a small LSS terrain encoder on the synthetic world.
# Every key is optional; see docs/training.md for all fields.
# Data: `monoforce world generate --out data/world-rigid --scene rigid --sequences 4`
#       then `monoforce fit-terrain data/world-rigid` (labels H_t*).
seed: 0
device: auto
out_dir: runs/default
grid: {resolution: 0.1, size: 128}
data:
  train: [data/world-rigid]
  val: []               # empty: the last val_fraction of the train sequences
  val_fraction: 0.2
  horizon: 2.0
  image_size: [128, 192]
  batch_size: 4
  num_workers: 0
  augment: true
model:
  robot: marv
  dt: 0.01
  encoder: {}           # monoforce.encoder.EncoderConfig fields (image_size / grid come from above)
loss:
  lambda_g: 1.0
  lambda_d: 0.01
  terrain_weight: 1.0
  traj_weight: 0.0      # > 0 adds the end-to-end trajectory loss through the physics
  traj_chunk: 1.0
optim:
  name: adamw
  lr: 1.0e-3
  weight_decay: 1.0e-4
  epochs: 20
  scheduler: cosine
log:
  every_steps: 10
  tensorboard: auto
