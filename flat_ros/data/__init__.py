"""Training and evaluation data: the synthetic sensor simulator, the pairs format, data set loaders, augmentations."""
