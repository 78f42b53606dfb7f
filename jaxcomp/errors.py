"""Exceptions that the CLI turns into one-line error messages and a non-zero exit."""


class JaxcompError(Exception):
    """Base class: a user-facing error with a message that names the file, topic or frame."""


class SequenceError(JaxcompError):
    """A jaxcomp-sequence/1 directory is missing a file or holds invalid data."""


class BagError(JaxcompError):
    """A rosbag cannot be read or lacks what extraction needs."""


class DatasetError(JaxcompError):
    """A dataset in another layout (a TUM RGB-D directory) cannot be read or lacks what the
    import needs."""


class CheckpointError(JaxcompError):
    """A checkpoint or weights file cannot be read or does not match the model."""


class ConfigError(JaxcompError, ValueError):
    """A setting is outside its domain (see :mod:`jaxcomp.domains`); a ValueError too, so that
    library callers can catch it as one."""


class UsageError(JaxcompError):
    """The command line itself is incomplete or contradictory (exit status 2, like argparse's
    own usage errors), where argparse cannot see it: e.g. an option that a --config file may
    supply instead."""
