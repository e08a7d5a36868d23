"""Correspondence prediction: dustbin Sinkhorn, coarse superpoint matching, point-to-node patches, fine matching."""
