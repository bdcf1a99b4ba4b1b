"""Layer 5, pictures: Rerun recordings of trials and rollouts, stick figures."""
