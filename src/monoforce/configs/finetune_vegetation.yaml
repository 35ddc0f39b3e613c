# Stage 2 (paper: fine-tune on RobinGas): the vegetation world, starting from stage 1's best model.
# monoforce world generate --out data/world-vegetation --scene vegetation --sequences 8
# monoforce fit-terrain data/world-vegetation
seed: 0
out_dir: runs/finetune_vegetation
init_from: runs/pretrain_rigid/best.pt
data:
  train: [data/world-vegetation]
  val_fraction: 0.2
  image_size: [128, 192]
  batch_size: 4
model:
  robot: marv
loss:
  lambda_g: 1.0
  lambda_d: 0.01
  traj_weight: 0.1     # the physics loss sharpens H_t where vegetation hides the support
optim:
  lr: 3.0e-4
  epochs: 10
