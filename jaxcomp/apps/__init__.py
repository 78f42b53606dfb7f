"""The applications built on the graph and the runtime, one module each; the command line
(:mod:`jaxcomp.cli`) parses options and calls one function of these.

* :mod:`~jaxcomp.apps.demo`: ``jaxcomp demo``, a delay-compensated clip of the built-in world;
* :mod:`~jaxcomp.apps.bench`: ``jaxcomp bench``, the graph and its stages timed;
* :mod:`~jaxcomp.apps.replay`: ``jaxcomp replay``, a recording through the emulated link and
  the live runtime;
* :mod:`~jaxcomp.apps.ros`: ``jaxcomp ros``, the live ROS 1 node.

Layering (each imports only from the layers below it; tests/test_layers.py checks it, and
docs/architecture.md describes it): the base (errors, domains, file I/O); the graph's stages,
checkpoints, the training loop and the data formats (``camera``, ``kinematics``, ``render``,
``fill``, ``baselines``, ``checkpoint``, ``training``, ``data``); the networks (``models``);
``metrics`` and ``pipeline``; the assembly (``graph``); learning and evaluation
(``dynamics``, ``adapt``, ``tasks``, ``evaluation``); the runtime (``runtime``); these
applications; the command line (``cli``).
"""
