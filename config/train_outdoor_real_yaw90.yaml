# Heading curriculum of `flat-ros adapt`, a stage after config/train_outdoor_real.yaml (45 degrees): the same recipe (mined real
# pairs mixed with simulator pairs of the real-sensor models and clutter, tilt up to 5 degrees) with one cloud of
# every pair turned by up to 90 degrees about the up axis, at lr 3e-5, from the stage before's weights:
#   flat-ros adapt SOURCE... --preset outdoor --train-config config/train_outdoor_real_yaw90.yaml --init-weights W --out DIR --steps N
preset: outdoor
output_dir: runs/outdoor_real    # adapt writes to OUT/training instead
seed: 17
data:
  source: pairs                  # adapt sets the mined pairs and data.sim_ratio
  kind: outdoor
  train_seed_start: 360000       # seeds of the simulator part; no other run uses them, test sets use >= 10^6
  overlap_range: [0.2, 0.95]
  separation_range_m: [2, 25]
  sensor: random                 # simulator: one of the real-sensor models per pair
  clutter: true                  # simulator: vegetation, parked cars, poles, uneven ground
  height_jitter_m: 0.3           # simulator: sensor height varies by up to this
  pitch_jitter_deg: 2.0          # simulator: and its pitch by up to this
  val_seed_start: 500000
  val_pairs: 8
  data_dir: null
  num_workers: 1
  augment: true
  augment_yaw_deg: 90           # one cloud turned by up to this about z
  augment_tilt_deg: 5            # and tilted by up to this about a random horizontal axis
optim:
  lr: 3.0e-5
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
  snapshot_every: 100
  log_every: 10
