"""jaxcomp: delay-compensated video feeds for field-robot teleoperation, in JAX."""

__version__ = "0.1.0"
