"""gaitdrake: a physics-decoder VAE for human gait on Drake's differentiable contact dynamics.

Layers, each a subpackage importing only from itself and those before it:
io -> body -> data -> physics -> viz -> audit -> track -> vae -> cli; errors and resources (the
package data) sit beneath all (tests/test_layout.py checks the import graph).
Importing the package does no work.
"""
__version__ = "0.1.0"
