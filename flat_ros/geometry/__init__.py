"""Pure geometry (no learning, no ROS): rigid transforms, voxel grids, neighbour pyramids."""
