# FLAT preset for outdoor spinning-LiDAR scans (KITTI-like). Every hyper-parameter of the model lives here.
# This is the compact CPU variant (fewer channels; the input is voxelised at the fine-matching resolution
# so the finest encoder stage of the paper network is dropped; every module of the paper kept); config/outdoor_paper.yaml
# holds the paper-sized network for users with GPUs.
preset: outdoor
weights: outdoor.safetensors        # resolved inside flat_ros/weights/ unless absolute; null = untrained
preprocessing:
  voxel_size: 0.6   # input voxel v (m); paper: 0.3 m with one more stage
  max_points: 20000                # cap after voxelisation (random subset, seeded)
  min_points: 100                  # fewer finite points than this: registration fails with a reason
  range_crop: [1.5, 60.0]           # [min_range, max_range] in metres from the sensor, or null
  num_stages: 4   # pyramid stages: superpoints at v * 2^(S-1) = 4.8 m
  radius_factor: 4.25              # r_s = radius_factor * v * 2^(s-1)
  neighbor_limits: [58, 58, 55, 58]   # per-stage neighbour caps: 80th percentile on simulator pairs (seeds 200000-200005)
backbone:
  input_dim: 1                     # constant 1 feature per point, as in GeoTransformer
  init_dim: 32                     # paper: 64
  kernel_size: 15
  sigma_factor: 2.0                # KPConv sigma = sigma_factor * v_s
  group_norm: 8                    # paper: 32
  coarse_dim: 256                  # encoder output width at the superpoints (paper: 1024)
  fine_dim: 32                     # decoder output width (paper: 32)
  fine_stage: 0   # 0-based pyramid stage of the fine points (0 = 0.6 m, as GeoTransformer)
transformer:
  hidden_dim: 128                  # b (the spec's outdoor width; the paper's indoor b is 256)
  num_heads: 4
  blocks: [self, cross, self, cross, self, cross]
  sigma_d: 4.8                     # distance embedding scale (m) = superpoint voxel
  sigma_a: 15.0                    # angle embedding scale (degrees)
  angle_k: 3                       # triplet neighbours in self-attention
  embedding_table_size: 512        # 1-D lookup table resolution for Linear(sinusoid(x))
  embedding_dim: 16                # width of the geometric embeddings r (self and cross; a bottleneck, then W_P / W^R)
cross_geometry:
  num_neighbors: 10                # k neighbours for the local covariance
  angle_neighbors: 10              # k_a nearest of them in the cross-angle maximum (paper: all k; 3: transformer ~12 % faster, other weights)
  neighbor_radius: 14.4            # ball radius r (m)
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
  min_correspondences: 128         # at least this many best pairs: on real scans few pass tau_c (model card)
  temperature_init: 0.1            # scores = -C / temperature (learnable, > 0)
  dustbin_init: -5.0               # initial dustbin score (learnable); break-even cost 0.5 at T = 0.1
  overlap_head: true               # superpoint overlap scores mu concatenated before the decoder (Sec. 3.3)
patches:
  num_points_in_patch: 128         # K
  local_attention_tau: 1.0         # temperature (m^2) of the dual softmax over squared distances
fine_matching:
  sinkhorn_iterations: 100
  min_score: 0.0                   # drop fine correspondences scored below this
  feature_score: unit_distance     # unit_distance (paper; the circle-loss distance) | dot (GeoTransformer)
  temperature: 0.1                 # fixed temperature of unit_distance
  dustbin_init: -7.5               # dustbin score: break-even distance 0.75, between the circle margins
estimation:
  method: seeded_ransac            # lgr, ransac (open3d's; not repeatable) or seeded_ransac; RANSAC on the top 500 registers more pairs with these weights
  acceptance_radius: 0.6           # inlier threshold (m)
  lgr_rounds: 5
  lgr_min_correspondences: 3
  ransac_max_iterations: 50000
  ransac_confidence: 0.999
  ransac_distance: 0.3
  ransac_top_k: 500                # RANSAC on the k best-scored correspondences (0: all; the paper samples 5000..250)
refinement:
  method: open3d                   # none | kiss_icp | open3d (the default of the tools and the node; the demo: kiss_icp)
  verify: true                     # keep ICP's transform only if it fits at least as closely as its start
  verify_support_radius: 0.9       # support: learned matches mapped within this distance (3 x ransac_distance)
  verify_min_support: 0.0          # support check off: on the outdoor selection set it blocked the one pair ICP saved
  open3d_variant: point_to_plane   # point_to_plane | gicp (method open3d)
  max_iterations: 50               # ICP iterations (both back ends)
  kiss_max_points_per_voxel: 20    # KISS-ICP voxel hash map capacity
  kiss_convergence_criterion: 0.0001   # KISS-ICP stops when the pose update is smaller
  max_correspondence_distance: 1.0
  voxel_size: 0.5
  max_points: 50000                # cap per cloud after the refinement's voxels (seeded subset): bounds ICP's time
loss:
  positive_radius: 0.21             # r_p
  negative_radius: 0.75             # r_n
  positive_margin: 0.1             # Delta_p
  negative_margin: 1.4             # Delta_n
  log_scale: 24.0                  # initial circle-loss scale omega (learned, >= 1)
  overlap_weight: 1.0              # weight of the overlap-score BCE (our addition; the paper is silent)
heading_search:                    # answers the gate rejects: KISS-Matcher, further hypotheses, turns about z (level LiDAR)
  below_confidence: 0.03           # search when the gate rejects the first estimate (no calibration: below this; 0: never)
  angles_deg: [90, 180, 270]       # turns tried (180: loops closed driving the other way)
  min_fit_gain: 0.01               # a candidate replaces the estimate only if its fit is higher by this much
  fit_radius: 0.3                  # fit: share of source points this close to the target (m; 1.0 prefers flipped streets)
  hypotheses: 3                    # RANSAC hypotheses per heading (sequential: each on the matches the others leave)
  scales: [1.15]                   # input scales tried besides 1, every heading at each (trained with scales 0.8-1.2)
  classical: kiss_matcher          # also weigh this classical global registration's answer, refined (null: none)
  steep_surfaces: true             # fits and the classical candidate count walls, poles, facades, not the ground's rings
  bev_correlation:                 # candidates from both scans' plans seen from above, slid over each other at every yaw
    cell: 0.5                      # grid cell (m)
    yaw_step_deg: 5                # yaws tried: 0, 5, ..., 355
    candidates: 6                  # best distinct poses refined by ICP and weighed (first, before KISS-Matcher)
baselines:                         # classical methods of --method and --baselines (flat-ros benchmark)
  fpfh_ransac:
    voxel_size: 0.5
  kiss_matcher:
    voxel_size: 0.3                # the KISS-Matcher authors' setting for LiDAR scans
time_budget_s: 2.0                 # s per pair, search included (null: no limit); on 63 train-range pairs 54 right at 2 s, 50 at 1.5 s
protocol: kitti                    # the success criterion p_correct estimates: RRE < 5 deg and RTE < 2 m
min_p_correct: null                 # default gate: accept when p_correct >= this (null: the value stored with the calibration)
