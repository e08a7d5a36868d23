"""The learned parts of FLAT (PyTorch): KPConv-FPN backbone, transformer blocks, matching heads."""
