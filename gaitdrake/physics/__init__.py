"""Layer 4, physics: Drake's discrete contact dynamics as differentiable torch operations.

`Physics` (gaitdrake.physics.bridge) is the public entry point; the engine, the implicit-function
Jacobian, its closed-form tree derivatives and the worker processes sit beneath it.
"""
from gaitdrake.physics.bridge import Physics

__all__ = ["Physics"]
