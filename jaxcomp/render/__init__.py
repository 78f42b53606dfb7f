"""Soft sphere rendering of coloured point clouds (Pulsar-style blending, tiled or scatter).

* :mod:`jaxcomp.render.blend`: the one definition of the blend, Eqs. (B1)-(B5);
* :mod:`jaxcomp.render.raster`: its scatter (CPU) and tiled (GPU) lowerings;
* this module: the sphere radii of a point cloud (footprint rules).
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxcomp.render.raster import RenderConfig, RenderOutput, rasterize

__all__ = ["RenderConfig", "RenderOutput", "rasterize", "sphere_radii", "PAPER_R",
           "DEFAULT_FOOTPRINT"]

PAPER_R = 3e-3  # the paper's radius factor R at 1280 px
DEFAULT_FOOTPRINT = 0.7  # s of the "pixel" rule; measured in eval/footprint.py (docs/renderer.md)


def sphere_radii(points_cam: jnp.ndarray, K: jnp.ndarray, width: int, rule: str = "pixel",
                 scale: float = DEFAULT_FOOTPRINT, paper_R: float = PAPER_R) -> jnp.ndarray:
    """World radius of each point's sphere, measured from the camera that saw it.

    ``rule`` names how the radius is chosen (``PipelineConfig.radius_rule``); each rule has one
    parameter: ``scale`` for "pixel" (``PipelineConfig.footprint_px``), ``paper_R`` for "paper"
    (``PipelineConfig.paper_R``). The other one is ignored.

    Rules:
      * ``"pixel"``: r = s z^2 / (f ||p||), s times the world size of one source pixel at the
        point, measured across its ray (a pixel spans z / f on a fronto-parallel plane, and
        cos(theta) = z / ||p|| of that across an off-axis ray). Re-rendered from the source
        view the sphere is s px in radius everywhere in the image, also in the corners of a
        wide lens, and it grows as a camera approaches the point, as the surface it samples
        does.
      * ``"paper"``: r = R K_w ||P_src - p|| / (2 K_f) (paper, Sec. III-C), with Pulsar's sensor
        width K_w and focal length K_f; since f_px = K_f W / K_w this is R W ||p|| / (2 f_px):
        about R W / 2 px (2 px at 1280 px for R = 3e-3), scaling with the image width.

    Args:
      points_cam: (..., 3) float points p in the source camera frame [m].
      K: (3, 3) source intrinsics; f is the mean of fx and fy [px].
      width: source image width W [px] (read by the "paper" rule only).
      rule: "pixel" or "paper".
      scale: s of the "pixel" rule: the sphere's radius in source pixels, as seen from the
        source camera.
      paper_R: R of the "paper" rule (a fraction of the image width).

    Returns:
      (...,) float radii [m].

    Raises:
      ValueError: an unknown rule.
    """
    f = 0.5 * (K[0, 0] + K[1, 1])
    if rule == "pixel":
        z = points_cam[..., 2]
        t = jnp.linalg.norm(points_cam, axis=-1)
        return scale * z * z / (f * jnp.where(t > 0, t, 1.0))
    if rule == "paper":
        return paper_R * width * jnp.linalg.norm(points_cam, axis=-1) / (2.0 * f)
    raise ValueError(f"unknown radius rule {rule!r} (expected 'pixel' or 'paper')")
