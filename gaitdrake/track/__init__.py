"""Layer 7, trajectory optimisation: the initial state and torques whose simulation tracks a trial."""
