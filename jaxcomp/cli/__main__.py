"""``python -m jaxcomp.cli``: the console script (:func:`jaxcomp.cli.console`)."""

from jaxcomp.cli import console

console()
