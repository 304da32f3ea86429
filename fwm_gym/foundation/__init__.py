"""The pretrained foundation world model: a universe of simulated object worlds, the model, its training."""
