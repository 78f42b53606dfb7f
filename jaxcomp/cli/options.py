"""Argument types shared by every command: :mod:`jaxcomp.domains`' value parsers (one parser
per kind of value), re-exported for the command modules."""

from jaxcomp.domains import parse_floats, parse_ints, parse_size, size_type

__all__ = ["parse_size", "size_type", "parse_ints", "parse_floats"]
