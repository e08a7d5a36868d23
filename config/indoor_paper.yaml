# FLAT preset for indoor RGB-D fragments (3DMatch-like). Every hyper-parameter of the model lives here.
# This is the paper-sized network (GeoTransformer/FLAT widths), for users with GPUs; config/indoor.yaml is the
# compact CPU variant that ships with weights.
preset: indoor_paper
weights: null        # no shipped weights: train with config/train_indoor_paper.yaml
preprocessing:
  voxel_size: 0.025                # input voxel v (m)
  max_points: 30000                # cap after voxelisation (random subset, seeded)
  min_points: 100                  # fewer finite points than this: registration fails with a reason
  range_crop: null                 # [min_range, max_range] in metres from the sensor, or null
  num_stages: 4                    # pyramid stages: superpoints at v * 2^(S-1) = 0.2 m
  radius_factor: 2.5               # r_s = radius_factor * v * 2^(s-1)
  neighbor_limits: [38, 46, 42, 37]   # per-stage neighbour caps: 80th percentile on simulator pairs (seeds 200000-200005)
backbone:
  input_dim: 1                     # constant 1 feature per point, as in GeoTransformer
  init_dim: 64   # as the paper / GeoTransformer
  kernel_size: 15
  sigma_factor: 2.0                # KPConv sigma = sigma_factor * v_s
  group_norm: 32                    # paper: 32
  coarse_dim: 1024   # encoder output width at the superpoints
  fine_dim: 32                     # decoder output width (paper: 32)
  fine_stage: 1                    # 0-based pyramid stage of the fine points (1 = 5 cm)
transformer:
  hidden_dim: 256   # b
  num_heads: 4
  blocks: [self, cross, self, cross, self, cross]
  sigma_d: 0.2                     # distance embedding scale (m) = superpoint voxel
  sigma_a: 15.0                    # angle embedding scale (degrees)
  angle_k: 3                       # triplet neighbours in self-attention
  embedding_table_size: 512        # 1-D lookup table resolution for Linear(sinusoid(x))
  embedding_dim: 32                # width of the geometric embeddings r (self and cross; a bottleneck, then W_P / W^R)
cross_geometry:
  num_neighbors: 10                # k neighbours for the local covariance
  angle_neighbors: 10              # k_a of them in the cross-angle maximum (paper: all k)
  neighbor_radius: 0.6             # ball radius r (m)
  alpha_init: 1.0                  # weight of the normal term in the intra-cloud cost (learnable, > 0)
  sigma_rho_init: 0.2              # learnable distance-embedding scale (> 0)
  sigma_theta_init: 15.0           # learnable angle-embedding scale (degrees, > 0)
  gw_epsilon: 0.002                # entropic regularisation of the Gromov-Wasserstein plan (relative to cost scale)
  gw_outer_iterations: 10
  gw_sinkhorn_iterations: 20
coarse_matching:
  eta: 0.1                         # weight of the eigen-feature term in the coarse cost
  sinkhorn_iterations: 100
  tau_c: 0.15                      # keep MNN pairs with score >= tau_c
  max_correspondences: 256         # cap on coarse pairs (highest scores)
  min_correspondences: 3           # fall back to top-k when fewer pass tau_c
  temperature_init: 0.1            # scores = -C / temperature (learnable, > 0)
  dustbin_init: -5.0               # initial dustbin score (learnable); break-even cost 0.5 at T = 0.1
  overlap_head: true               # superpoint overlap scores mu concatenated before the decoder (Sec. 3.3)
patches:
  num_points_in_patch: 64          # K
  local_attention_tau: 0.05        # temperature (m^2) of the dual softmax over squared distances
fine_matching:
  sinkhorn_iterations: 100
  min_score: 0.0                   # drop fine correspondences scored below this
  feature_score: unit_distance     # unit_distance (paper; the circle-loss distance) | dot (GeoTransformer)
  temperature: 0.1                 # fixed temperature of unit_distance
  dustbin_init: -7.5               # dustbin score: break-even distance 0.75, between the circle margins
estimation:
  method: lgr                      # lgr (local-to-global), ransac (open3d's; not repeatable) or seeded_ransac
  acceptance_radius: 0.1           # inlier threshold (m)
  lgr_rounds: 5
  lgr_min_correspondences: 3
  ransac_max_iterations: 50000
  ransac_confidence: 0.999
  ransac_distance: 0.05
  ransac_top_k: 0                  # RANSAC on the k best-scored correspondences (0: all; the paper samples 5000..250)
refinement:
  method: open3d                   # none | kiss_icp | open3d (the default of the tools and the node; the demo: kiss_icp)
  verify: true                     # keep ICP's transform only if it fits at least as closely as its start
  verify_support_radius: 0.15      # support: learned matches mapped within this distance (3 x ransac_distance)
  verify_min_support: 0.25         # ... and keeps this share of the learned matches' support
  open3d_variant: point_to_plane   # point_to_plane | gicp (method open3d)
  max_iterations: 50               # ICP iterations (both back ends)
  kiss_max_points_per_voxel: 20    # KISS-ICP voxel hash map capacity
  kiss_convergence_criterion: 0.0001   # KISS-ICP stops when the pose update is smaller
  max_correspondence_distance: 0.1
  voxel_size: 0.05
  max_points: 50000                # cap per cloud after the refinement's voxels (seeded subset): bounds ICP's time
loss:
  positive_radius: 0.0375          # r_p
  negative_radius: 0.1             # r_n
  positive_margin: 0.1             # Delta_p
  negative_margin: 1.4             # Delta_n
  log_scale: 24.0                  # initial circle-loss scale omega (learned, >= 1)
  overlap_weight: 1.0              # weight of the overlap-score BCE (our addition; the paper is silent)
heading_search:                    # off: RGB-D fragments share no up axis to turn about (see outdoor.yaml)
  below_confidence: 0.0
baselines:                         # classical methods of --method and --baselines (flat-ros benchmark)
  fpfh_ransac:
    voxel_size: 0.05
  kiss_matcher:
    voxel_size: 0.05
time_budget_s: 1.5                 # s per pair, search included; the classical candidate runs even if the first estimate spent it (null: none)
protocol: 3dmatch                  # the success criterion p_correct estimates: RMSE < 0.2 m
min_p_correct: null                 # default gate: accept when p_correct >= this (null: the value stored with the calibration)
