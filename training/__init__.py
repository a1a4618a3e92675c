"""deepvo training: the PyTorch model, the flow cache and the training loop (needs the `train` extra)."""
