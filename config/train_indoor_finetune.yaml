# Fine-tuning recipe for the indoor preset: a warm restart (lr 7.5e-5, seeds the first run never used) from the
# weights of config/train_indoor.yaml (whose schedule had decayed to 5e-5 by its step 4 500), on rooms with corner
# blocks and pillars:
#   flat-ros train --config config/train_indoor_finetune.yaml --init-weights runs/indoor/snapshots/step_4500.safetensors
# (stage 2 of the shipped indoor file, its step 1 600: flat_ros/weights/indoor.md)
preset: indoor
output_dir: runs/indoor_rooms
seed: 7
data:
  source: simulator              # simulator | pairs (a pairs-format directory, see data_dir) | 3dmatch | kitti
  kind: indoor
  train_seed_start: 200000       # seeds the first run (0 .. 6 000) never used; test sets use >= 10^6
  overlap_range: [0.1, 0.9]
  val_seed_start: 500000
  val_pairs: 8
  data_dir: null
  num_workers: 1
  augment: true
  augment_max_rotation_deg: 0    # the paper: 180 (full rotation), kept in train_indoor_paper.yaml; see the model card
optim:
  lr: 7.5e-5                     # 1.5 times where the first run had decayed to at its step 4 500 (1.5e-4 lost recall)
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
