"""Tests of the offline evaluation (jaxcomp.evaluation)."""
