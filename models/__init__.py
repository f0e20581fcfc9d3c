"""Plain PyTorch predictors (no Lightning, no Hydra): tensors in, tensors out."""
