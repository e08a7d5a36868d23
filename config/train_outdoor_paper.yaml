# Training recipe for the paper-sized outdoor network (preset outdoor_paper) on a GPU:
#   flat-ros train --config config/train_outdoor_paper.yaml            (one GPU)
#   torchrun --nproc_per_node 4 -m flat_ros.cli train --config config/train_outdoor_paper.yaml   (four GPUs)
# GeoTransformer's KITTI schedule (what FLAT trains with): Adam, lr 1e-4, weight decay 1e-6, lr x0.95 every 4
# epochs, 160 epochs, one pair per step, no gradient clipping. This trainer decays once per epoch, so an epoch
# here is four of GeoTransformer's: 40 epochs of 0.95. GeoTransformer's epoch is the 1338 training pairs of KITTI
# (4 x 1338 = 5352 steps per epoch here); on simulator data an epoch is steps_per_epoch fresh pairs. To train on
# KITTI itself set data.source: kitti, data_dir and steps_per_epoch: 5352.
# Each rank draws its own pairs, so N ranks see N pairs per step at the same learning rate (GeoTransformer
# multiplies the learning rate by N under DDP; do so in optim.lr if you want its behaviour).
preset: outdoor_paper
output_dir: runs/outdoor_paper
seed: 11
data:
  source: simulator              # simulator | pairs (a pairs-format directory, see data_dir) | 3dmatch | kitti
  kind: outdoor
  train_seed_start: 2000000      # seeds [start, start + steps * ranks): above every evaluation set's (docs/training.md)
  overlap_range: [0.3, 0.95]
  val_seed_start: 2900000        # above the training seeds of up to 8 ranks (100000 steps * 8)
  val_pairs: 100
  data_dir: null
  num_workers: 6                 # simulator and neighbour pyramids run in these worker processes
  augment: true
  augment_max_rotation_deg: 180  # indoor only: the outdoor (KITTI) augmentation rotates nothing
optim:
  lr: 1.0e-4
  weight_decay: 1.0e-6
  lr_decay: 0.95                 # multiplied per epoch (= every 4 GeoTransformer epochs)
  grad_clip: 0.0                 # GeoTransformer does not clip
  epochs: 40
  steps_per_epoch: 2500
  amp: true                      # mixed precision, used only on CUDA
training:
  num_fine_pairs: 128            # GeoTransformer's num_targets
  min_pair_overlap: 0.1          # GeoTransformer's positive_overlap
  checkpoint_every: 500          # steps
  snapshot_every: 2000           # steps: weights kept in snapshots/ for checkpoint selection (0: none)
  log_every: 50
