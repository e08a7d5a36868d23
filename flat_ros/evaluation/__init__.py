"""Evaluation: the paper's metrics, the official 3DMatch protocol, and the ``flat-ros benchmark`` runner."""
