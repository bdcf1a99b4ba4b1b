"""gaitdrake: a physics-decoder VAE for human gait on Drake's differentiable contact dynamics.

Data flows one way: mocap -> cycles/dataset -> skeleton -> physics -> scaling -> model -> loss
-> train, with audit, recording and cli consuming the outputs. Importing the package does no work.
"""
__version__ = "0.1.0"
