"""Soft sphere rendering of coloured point clouds (Pulsar-style blending, tiled or scatter).

* :mod:`jaxcomp.render.blend`: the one definition of the blend, Eqs. (B1)-(B5);
* :mod:`jaxcomp.render.raster`: its scatter (CPU) and tiled (GPU) lowerings;
* this module: sphere radii (footprint rules) and rendering world-frame clouds from a pose.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxcomp import camera
from jaxcomp.render.raster import RenderConfig, RenderOutput, rasterize

__all__ = ["RenderConfig", "RenderOutput", "rasterize", "sphere_radii", "render_points",
           "PAPER_R", "DEFAULT_FOOTPRINT"]

PAPER_R = 3e-3  # the paper's radius factor R at 1280 px
DEFAULT_FOOTPRINT = 0.7  # s of the "pixel" rule; measured in eval/footprint.py (README)


def sphere_radii(points_cam: jnp.ndarray, K: jnp.ndarray, width: int, rule: str = "pixel",
                 scale: float = DEFAULT_FOOTPRINT, paper_R: float = PAPER_R) -> jnp.ndarray:
    """World radius of each point's sphere, measured from the camera that saw it.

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
      points_cam: (..., 3) points in the source camera frame.
      K: (3, 3) source intrinsics.
      width: source image width [px].
      rule: "pixel" or "paper".
      scale: s of the "pixel" rule.
      paper_R: R of the "paper" rule.

    Returns:
      (...,) radii [m].
    """
    f = 0.5 * (K[0, 0] + K[1, 1])
    if rule == "pixel":
        z = points_cam[..., 2]
        t = jnp.linalg.norm(points_cam, axis=-1)
        return scale * z * z / (f * jnp.where(t > 0, t, 1.0))
    if rule == "paper":
        return paper_R * width * jnp.linalg.norm(points_cam, axis=-1) / (2.0 * f)
    raise ValueError(f"unknown radius rule {rule!r} (expected 'pixel' or 'paper')")


def render_points(config: RenderConfig, gamma, points_world: jnp.ndarray, colors: jnp.ndarray,
                  radii: jnp.ndarray, valid: jnp.ndarray, K: jnp.ndarray,
                  T_world_camera: jnp.ndarray) -> RenderOutput:
    """Renders world-frame spheres from a camera pose.

    Args:
      config: static render settings.
      gamma: scalar blending temperature.
      points_world: (N, 3) sphere centres in the world.
      colors: (N, 3) colours in [0, 1].
      radii: (N,) radii [m].
      valid: (N,) bool.
      K: (3, 3) intrinsics of the rendered view.
      T_world_camera: (4, 4) camera-to-world pose of the rendered view.

    Returns:
      The RenderOutput of that view.
    """
    centers = camera.transform_points(camera.inverse(T_world_camera), points_world)
    return rasterize(config, gamma, centers, colors, radii, valid, K)
