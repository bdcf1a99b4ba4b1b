"""Layer 2, the body: the Drake skeleton (SDF -> MultibodyPlant, named state layout, marker
kinematics), inverse kinematics, and the linear marker scaling between model and lab."""
