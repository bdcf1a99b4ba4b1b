"""Layer 3, data sets: gait events and cycles, resampling and windows for training, and the
built-in synthetic corpus."""
