"""Tests of data formats and importers (jaxcomp.data)."""
