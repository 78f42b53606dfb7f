"""The applications built on the graph and the runtime, one module each; the command line
(:mod:`jaxcomp.cli`) parses options and calls one function of these.

* :mod:`~jaxcomp.apps.demo`: ``jaxcomp demo``, a delay-compensated clip of the built-in world;
* :mod:`~jaxcomp.apps.bench`: ``jaxcomp bench``, the graph and its stages timed;
* :mod:`~jaxcomp.apps.replay`: ``jaxcomp replay``, a recording through the emulated link and
  the live runtime;
* :mod:`~jaxcomp.apps.ros`: ``jaxcomp ros``, the live ROS 1 node.

Layering (each imports only from the layers below it): the graph's stages (``camera``,
``kinematics``, ``render``, ``fill``, ``pipeline``) and its assembly (``graph``); the models,
data formats and I/O (``models``, ``data``, ``checkpoint``); learning and evaluation
(``tasks``, ``adapt``, ``evaluation``); the runtime (``runtime``); these applications; the
command line (``cli``).
"""
