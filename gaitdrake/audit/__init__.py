"""Layer 6, the physics-consistency audit of a gait: residuals, contact, penetration, skating,
friction-cone and joint-limit violations, ground reaction forces; reports and OpenSim exports."""
