"""Tests of the command line (jaxcomp.cli)."""
