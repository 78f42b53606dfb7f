"""jaxcomp's test suite: a package, so that its modules import shared code as ``tests.helpers``.

pytest (its default ``prepend`` import mode) puts the repository root on ``sys.path`` for a
package of tests, and ``pythonpath`` in pyproject.toml does too, whatever the import mode.
"""
