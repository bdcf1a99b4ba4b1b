"""Layer 8, the physics-decoder VAE: configuration, model, loss, training and evaluation."""
