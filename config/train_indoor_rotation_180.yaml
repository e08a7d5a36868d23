# Rotation curriculum for the indoor preset, last stage: from the third stage (config/train_indoor_rotation_135.yaml),
# one cloud of each pair turned by up to 180 degrees about any axis; new seeds, the same rooms:
#   flat-ros train --config config/train_indoor_rotation_180.yaml --init-weights runs/indoor_rot135/snapshots/step_300.safetensors
preset: indoor
output_dir: runs/indoor_rot180
seed: 7
data:
  source: simulator              # simulator | pairs (a pairs-format directory, see data_dir) | 3dmatch | kitti
  kind: indoor
  train_seed_start: 280000       # seeds no other run used (the previous stage: 260 000+); test sets use >= 10^6
  overlap_range: [0.1, 0.9]
  val_seed_start: 500000
  val_pairs: 8
  data_dir: null
  num_workers: 1
  augment: true
  augment_max_rotation_deg: 180  # the paper's full range, the last stage of the curriculum
optim:
  lr: 5.0e-5                     # below the fine-tune's 7.5e-5: keep what the network knows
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
