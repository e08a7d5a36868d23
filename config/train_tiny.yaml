# A tiny training recipe for the tests and for smoke-testing an installation (seconds per step on one CPU core):
# the compact indoor network on small simulator clouds, two epochs of two steps, two validation pairs.
#   flat-ros train --config config/train_tiny.yaml --out /tmp/flat_tiny
preset: indoor
output_dir: runs/tiny
seed: 3
overrides:                       # merged into the preset by load_config; runtime keys only, so the weights
  preprocessing:                 # written here load into the plain indoor preset
    max_points: 300              # tiny clouds (the preset's cap is 20000)
  coarse_matching:
    sinkhorn_iterations: 20      # preset: 100
data:
  source: simulator
  kind: indoor
  train_seed_start: 0
  overlap_range: [0.4, 0.9]
  val_seed_start: 500000
  val_pairs: 2
  data_dir: null
  num_workers: 0
  augment: true
  augment_max_rotation_deg: 180  # largest random rotation of one cloud (indoor; the paper: full rotation)
optim:
  lr: 1.0e-4
  weight_decay: 1.0e-6
  lr_decay: 0.95                 # multiplied per epoch
  grad_clip: 10.0
  epochs: 2
  steps_per_epoch: 2
  amp: false
training:
  num_fine_pairs: 16
  min_pair_overlap: 0.1
  checkpoint_every: 2            # steps
  snapshot_every: 3              # steps: weights kept in snapshots/ for checkpoint selection (0: none)
  log_every: 1
