# Fine-tuning recipe for the outdoor preset on KITTI-protocol simulator pairs (scans 10-20 m apart, as KITTI's
# training pairs are at least 10 m apart), starting from the weights of config/train_outdoor.yaml, which saw
# 0-60 m (stage 2 of the shipped outdoor file: flat_ros/weights/outdoor.md):
#   flat-ros train --config config/train_outdoor_kitti.yaml --init-weights runs/outdoor/snapshots/step_3900.safetensors
preset: outdoor
output_dir: runs/outdoor_kitti
seed: 11
data:
  source: simulator              # simulator | pairs (a pairs-format directory, see data_dir) | 3dmatch | kitti
  kind: outdoor
  train_seed_start: 100000       # seeds the first training run (0 .. 6 000) never used; test sets use >= 10^6
  overlap_range: [0.3, 0.95]
  separation_range_m: [10, 20]   # outdoor only: straight-line distance between the two scans
  val_seed_start: 500000
  val_pairs: 8
  data_dir: null
  num_workers: 1
  augment: true
  augment_max_rotation_deg: 180  # indoor only: the outdoor (KITTI) augmentation rotates nothing
optim:
  lr: 1.5e-4                     # about twice where the first run's schedule had decayed to at its step 3 900
  weight_decay: 1.0e-6
  lr_decay: 0.95                 # multiplied per epoch
  grad_clip: 10.0
  epochs: 20
  steps_per_epoch: 100
  amp: true                      # mixed precision, used only on CUDA
training:
  num_fine_pairs: 128            # ground-truth superpoint pairs (highest overlap) supervised by the fine loss
  min_pair_overlap: 0.1          # a superpoint pair counts as positive above this overlap ratio
  checkpoint_every: 50           # steps
  snapshot_every: 100            # steps: weights kept in snapshots/ for checkpoint selection (0: none)
  log_every: 10
