# Heading-free fine-tuning of the outdoor preset on simulator pairs: one cloud of every pair is turned by any angle
# about the up axis and tilted by up to 3 degrees, so the network registers turned pairs itself (a loop closure
# revisits a place from any heading). Measured (outdoor card, rejected) from the simulator-only stage-1 file:
#   flat-ros train --config config/train_outdoor_yaw.yaml --init-weights runs/outdoor/snapshots/step_3900.safetensors
preset: outdoor
output_dir: runs/outdoor_yaw
seed: 13
data:
  source: simulator              # simulator | pairs (a pairs-format directory, see data_dir) | 3dmatch | kitti
  kind: outdoor
  train_seed_start: 200000       # seeds no other run uses; test sets use >= 10^6
  overlap_range: [0.2, 0.95]
  separation_range_m: [2, 25]    # outdoor only: straight-line distance between the two scans
  val_seed_start: 500000
  val_pairs: 8
  data_dir: null
  num_workers: 1
  augment: true
  augment_yaw_deg: 180           # outdoor: one cloud turned by up to this about z
  augment_tilt_deg: 3            # outdoor: and tilted by up to this about a random horizontal axis
optim:
  lr: 2.0e-4
  weight_decay: 1.0e-6
  lr_decay: 0.95                 # multiplied per epoch
  grad_clip: 10.0
  epochs: 40
  steps_per_epoch: 100
  amp: true                      # mixed precision, used only on CUDA
training:
  num_fine_pairs: 128            # ground-truth superpoint pairs (highest overlap) supervised by the fine loss
  min_pair_overlap: 0.1          # a superpoint pair counts as positive above this overlap ratio
  checkpoint_every: 50           # steps
  snapshot_every: 100            # steps: weights kept in snapshots/ for checkpoint selection (0: none)
  log_every: 10
