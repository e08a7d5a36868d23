# Recipe of `flat-ros adapt` with turns, the first stage of the outdoor heading curriculum: real LiDAR pairs mined
# from a recording, mixed with simulator pairs drawn with the real-sensor models and clutter (so the model does not
# forget the simulator and sees varied sensors), one cloud of every pair turned by up to 45 degrees about the up axis
# and tilted by up to 5 degrees (hand-held and car-mounted sensors). Stage 4 of the shipped outdoor file ran it with
# --lr 3e-5 from stage 3 (config/train_outdoor_real_gentle.yaml); config/train_outdoor_real_yaw90.yaml and
# _yaw180.yaml widen the turns to 90 and 180 degrees (flat_ros/weights/outdoor.md).
#   flat-ros adapt SOURCE... --preset outdoor --train-config config/train_outdoor_real.yaml --out DIR --steps N
preset: outdoor
output_dir: runs/outdoor_real    # adapt writes to OUT/training instead
seed: 17
data:
  source: pairs                  # adapt sets the mined pairs and data.sim_ratio
  kind: outdoor
  train_seed_start: 300000       # seeds of the simulator part; no other run uses them, test sets use >= 10^6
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
  augment_yaw_deg: 45            # one cloud turned by up to this about z (the curriculum's first stage)
  augment_tilt_deg: 5            # and tilted by up to this about a random horizontal axis
optim:
  lr: 1.0e-4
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
