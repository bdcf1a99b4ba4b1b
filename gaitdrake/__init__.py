"""gaitdrake: a physics-decoder VAE for human gait on Drake's differentiable contact dynamics.

Layers, each a subpackage importing only those before it:
io -> body -> data -> physics -> viz -> audit -> track -> vae -> cli (errors sits beneath all).
Importing the package does no work.
"""
__version__ = "0.1.0"
