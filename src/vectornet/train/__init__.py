"""Training, evaluation and prediction: configuration, checkpoints, the training loop, DDP plumbing."""
