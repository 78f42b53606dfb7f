"""Tests of the networks (jaxcomp.models)."""
