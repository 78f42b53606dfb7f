"""Tests of the applications (jaxcomp.apps)."""
