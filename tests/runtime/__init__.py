"""Tests of the live runtime (jaxcomp.runtime)."""
