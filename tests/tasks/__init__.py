"""Tests of training (jaxcomp.training, jaxcomp.tasks)."""
