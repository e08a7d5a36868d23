# Gentle recipe of `flat-ros adapt` for the outdoor weights on CPU, stage 3 of the shipped outdoor file (its card,
# flat_ros/weights/outdoor.md): real LiDAR pairs mined from a recording, mixed with simulator pairs of the kind
# stages 1-2 were trained on (default sensor, no clutter, KITTI-like separations), no new augmentation (stages 1-2
# saw no turns about z) and a learning rate a fifth of the KITTI fine-tune's, so that a few hundred CPU steps teach
# the network real scans' appearance without losing what it knows. The heading curriculum then adds turns about z
# (config/train_outdoor_real.yaml with --lr 3e-5, then _yaw90.yaml and _yaw180.yaml).
#   flat-ros adapt SOURCE... --preset outdoor --train-config config/train_outdoor_real_gentle.yaml --out DIR --steps N
preset: outdoor
output_dir: runs/outdoor_real_gentle   # adapt writes to OUT/training instead
seed: 19
data:
  source: pairs                  # adapt sets the mined pairs and data.sim_ratio
  kind: outdoor
  train_seed_start: 320000       # seeds of the simulator part; no other run uses them, test sets use >= 10^6
  overlap_range: [0.3, 0.95]
  separation_range_m: [5, 20]
  val_seed_start: 500000
  val_pairs: 8
  data_dir: null
  num_workers: 1
  augment: true
  augment_yaw_deg: 0             # none: the weights it starts from (stage 2) were trained without turns about z
  augment_tilt_deg: 0
optim:
  lr: 3.0e-5                     # a fifth of the KITTI fine-tune's 1.5e-4
  weight_decay: 1.0e-6
  lr_decay: 0.95                 # multiplied per epoch
  grad_clip: 10.0
  epochs: 20
  steps_per_epoch: 100
  amp: true                      # mixed precision, used only on CUDA
training:
  num_fine_pairs: 128            # ground-truth superpoint pairs (highest overlap) supervised by the fine loss
  min_pair_overlap: 0.1          # a superpoint pair counts as positive above this overlap ratio
  checkpoint_every: 25           # steps
  snapshot_every: 0
  log_every: 10
