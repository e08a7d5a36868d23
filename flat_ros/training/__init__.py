"""Training-side code: ground-truth targets from a pair and its transform, and the paper's losses (Sec. 3.5)."""
