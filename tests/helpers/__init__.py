"""Code shared by the test modules (never imported by jaxcomp itself).

Test modules import from here (``from tests.helpers.training import TINY``), never from one
another; pytest fixtures shared across modules live in ``tests/conftest.py``. Subprocesses that
need these helpers run with the repository root on ``PYTHONPATH``.

* :mod:`.bagtools`: small synthetic ROS 1/2 bags with their ground truth.
* :mod:`.jax_cache`: a persistent XLA compilation cache for a block of tests.
* :mod:`.render_reference`: the brute-force numpy reference of the sphere blend.
* :mod:`.sequences`: small random jaxcomp-sequence/1 directories (conftest's fixtures).
* :mod:`.torch_helpers`: importing torch-based reference packages on this machine.
* :mod:`.training`: the tiny depth and inpainting set-ups of the training tests.
"""
