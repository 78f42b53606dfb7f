"""Tests of the measurement scripts (eval/)."""
