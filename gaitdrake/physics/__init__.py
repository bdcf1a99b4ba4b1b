"""Layer 4, physics: Drake's discrete contact dynamics as differentiable torch operations.

`Physics` (gaitdrake.physics.bridge) is the public entry point; the engine, the implicit-function
Jacobian, its closed-form tree derivatives and the worker processes sit beneath it.

`Physics` is loaded on first use: worker processes import gaitdrake.physics.pool, and with it
this package, and must not pay for importing torch.
"""

__all__ = ["Physics"]


def __getattr__(name: str):
    if name == "Physics":
        from gaitdrake.physics.bridge import Physics

        return Physics
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
