"""Training: ground-truth targets from a pair and its transform, the paper's losses (Sec. 3.5), and the trainer."""
