"""Procedurally textured scenes that are not crop rows: training data for a filler that must
generalise (issue 23).

The synthetic field (:mod:`jaxcomp.data.synth`) is one world: green rows on brown soil under
a blue sky. A filler trained only there learns to paint crop texture into every hole, which
on an indoor room, a yard or a field of another crop is worse than the classical fill. This
module renders another kind of world with exact depth: a room (floor, walls, ceiling) holding
random boxes and spheres, each surface with its own procedural texture (value noise, stripes,
checks, grain or a plain gradient, in random colours) under Lambert shading, seen by a
hand-held camera that walks, strafes and turns, so that the disocclusions are those of real
parallax: objects in front of walls, at every depth.

Every number is drawn from ``numpy.random.default_rng(seed)``: one seed is one scene and one
drive, reproducible. The output is an ordinary ``jaxcomp-sequence/1`` directory (depth at
``depth_scale`` 1000, ``T_base_camera`` the identity, no commands: the camera is carried, not
driven).

::

    from jaxcomp.data.procedural import RoomConfig, generate_room
    generate_room(RoomConfig(seed=3), "data/rooms/room-s3")
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from jaxcomp._progress import tqdm
from jaxcomp.data.sequence.schema import SequenceMeta
from jaxcomp.data.sequence.writer import SequenceWriter
from jaxcomp.domains import check_fields, setting
from jaxcomp.errors import SequenceError

TEXTURES = ("noise", "stripes", "checks", "grain", "plain")
_ROOM = np.array([[-5.0, -4.5, 0.0], [6.0, 4.5, 3.2]])  # the room's inner box [m]


@dataclasses.dataclass(frozen=True)
class RoomConfig:
    """One procedural room and the hand-held drive through it.

    Attributes:
      width, height: image size [px].
      n_frames: frames; rate_hz: their rate [Hz].
      seed: the scene, its textures and the drive.
      objects: (min, max) number of boxes and spheres.
      hfov_deg: (min, max) horizontal field of view [deg], drawn per scene.
      speed: (min, max) walking speed along the view [m/s]; the camera also strafes at up to
        ``strafe`` m/s and turns at up to ``yaw_rate`` rad/s, smoothly varying.
      depth_range: (min, max) metres of valid depth; farther or nearer reads 0 (unknown).
      edge_dropout: the fraction of depth-edge pixels read as unknown, as structured-light
        sensors lose depth at discontinuities.
      supersample: colour anti-aliasing factor (depth stays one ray per pixel centre).
      name: the sequence name (default ``room-s<seed>``).
    """

    width: int = setting(320, ge=16, le=4096)
    height: int = setting(180, ge=16, le=4096)
    n_frames: int = setting(48, ge=2, le=10000)
    rate_hz: float = setting(16.0, gt=0.0, le=1000.0)
    seed: int = setting(0, ge=0, le=2**32 - 1)
    objects: tuple[int, int] = setting((10, 24), ge=0, le=200, sequence=True)
    hfov_deg: tuple[float, float] = setting((55.0, 75.0), gt=10.0, lt=150.0, sequence=True)
    speed: tuple[float, float] = setting((0.1, 0.45), ge=0.0, le=5.0, sequence=True)
    strafe: float = setting(0.35, ge=0.0, le=5.0)
    yaw_rate: float = setting(0.6, ge=0.0, le=5.0)
    depth_range: tuple[float, float] = setting((0.2, 12.0), ge=0.0, le=60.0, sequence=True)
    edge_dropout: float = setting(0.5, ge=0.0, le=1.0)
    supersample: int = setting(2, ge=1, le=4)
    name: str | None = setting(None, kind="str")

    def __post_init__(self):
        for f in ("objects", "hfov_deg", "speed", "depth_range"):
            object.__setattr__(self, f, tuple(getattr(self, f)))
        check_fields(self, prefix="room: ")
        for f in ("objects", "hfov_deg", "speed", "depth_range"):
            lo, hi = getattr(self, f)
            if len(getattr(self, f)) != 2 or lo > hi:
                raise SequenceError(f"room: {f} must be (min, max) with min <= max, got "
                                    f"{getattr(self, f)}")


# ------------------------------------------------------------------------------- textures
def _value_noise(grid: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear value noise: ``grid`` (G, G) sampled at (u, v) in lattice units, wrapping."""
    g = grid.shape[0]
    iu, iv = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fu, fv = u - iu, v - iv
    fu, fv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)  # smoothstep: no lattice creases
    a, b = grid[iu % g, iv % g], grid[(iu + 1) % g, iv % g]
    c, d = grid[iu % g, (iv + 1) % g], grid[(iu + 1) % g, (iv + 1) % g]
    return (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv


def _random_colour(rng: np.random.Generator) -> np.ndarray:
    """A colour from anywhere in the gamut, biased away from the synthetic field's greens."""
    hsv = np.array([rng.uniform(0, 360), rng.uniform(0.05, 0.9), rng.uniform(0.15, 1.0)])
    h, s, v = hsv
    c = v * s
    x = c * (1 - abs((h / 60) % 2 - 1))
    m = v - c
    rgb = [(c, x, 0), (x, c, 0), (0, c, x), (0, x, c), (x, 0, c), (c, 0, x)][int(h // 60) % 6]
    return np.asarray(rgb) + m


@dataclasses.dataclass
class _Texture:
    kind: str
    a: np.ndarray  # (3,) colours
    b: np.ndarray
    scale: float  # [m] per lattice cell / stripe period
    grid: np.ndarray  # (G, G) noise lattice
    angle: float

    @classmethod
    def draw(cls, rng: np.random.Generator) -> _Texture:
        kind = TEXTURES[rng.choice(len(TEXTURES), p=[0.35, 0.2, 0.15, 0.15, 0.15])]
        return cls(kind, _random_colour(rng), _random_colour(rng),
                   float(np.exp(rng.uniform(np.log(0.03), np.log(0.8)))),
                   rng.uniform(0, 1, (64, 64)), float(rng.uniform(0, np.pi)))

    def __call__(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(N,) surface coordinates [m] -> (N, 3) colours in [0, 1]."""
        ca, sa = np.cos(self.angle), np.sin(self.angle)
        s, t = (ca * u + sa * v) / self.scale, (-sa * u + ca * v) / self.scale
        if self.kind == "noise":  # three octaves
            g = self.grid
            w = (0.6 * _value_noise(g, s, t) + 0.3 * _value_noise(g, 2 * s + 7, 2 * t)
                 + 0.1 * _value_noise(g, 4 * s, 4 * t + 3))
        elif self.kind == "stripes":
            w = 0.5 + 0.5 * np.sin(2 * np.pi * s + 2.0 * _value_noise(self.grid, 0.3 * s, 0.3 * t))
        elif self.kind == "checks":
            w = ((np.floor(s) + np.floor(t)) % 2).astype(np.float64)
        elif self.kind == "grain":
            w = _value_noise(self.grid, 8 * s, 8 * t)
        else:  # plain: a slow gradient
            w = 0.3 * _value_noise(self.grid, 0.1 * s, 0.1 * t)
        return self.a * (1 - w[:, None]) + self.b * w[:, None]


# ------------------------------------------------------------------------------- geometry
def _box_hits(o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray, inside: bool):
    """Ray / axis-aligned box (slab method). Returns (t, normal axis index, sign) per ray; t is
    the entry (outside boxes) or the exit (the room, seen from inside); inf where missed."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t0, t1 = (lo - o) * inv, (hi - o) * inv
    tmin, tmax = np.minimum(t0, t1), np.maximum(t0, t1)
    if inside:
        t = tmax.min(axis=1)
        axis = tmax.argmin(axis=1)
        ok = t > 0
    else:
        t = tmin.max(axis=1)
        axis = tmin.argmax(axis=1)
        ok = (t <= tmax.min(axis=1)) & (t > 1e-6)
    sign = -np.sign(d[np.arange(len(d)), axis])
    return np.where(ok, t, np.inf), axis, sign


def _sphere_hits(o: np.ndarray, d: np.ndarray, c: np.ndarray, r: float) -> np.ndarray:
    """Ray / sphere nearest positive t (inf where missed); d need not be unit."""
    oc = o - c
    a = np.sum(d * d, axis=1)
    b = 2 * np.sum(oc * d, axis=1)
    disc = b * b - 4 * a * (np.sum(oc * oc, axis=1) - r * r)
    sq = np.sqrt(np.maximum(disc, 0))
    t = (-b - sq) / (2 * a)
    return np.where((disc >= 0) & (t > 1e-6), t, np.inf)


@dataclasses.dataclass
class _Scene:
    boxes: list[tuple[np.ndarray, np.ndarray, _Texture]]
    spheres: list[tuple[np.ndarray, float, _Texture]]
    room: list[_Texture]  # per face: -x, +x, -y, +y, floor, ceiling
    light: np.ndarray
    ambient: float


def _trajectory(cfg: RoomConfig, rng: np.random.Generator):
    """Smooth hand-held motion: (N, 3) positions and (N,) yaw, pitch [rad]."""
    n, dt = cfg.n_frames, 1.0 / cfg.rate_hz
    t = np.arange(n) * dt

    def smooth(amp):  # a sum of three slow sinusoids, in [-amp, amp]
        f = rng.uniform(0.1, 0.6, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        w = rng.dirichlet(np.ones(3))
        return amp * np.sum(w[:, None] * np.sin(2 * np.pi * f[:, None] * t + ph[:, None]), 0)

    speed = rng.uniform(*cfg.speed)
    yaw = rng.uniform(-0.4, 0.4) + np.cumsum(smooth(cfg.yaw_rate)) * dt
    pitch = np.deg2rad(rng.uniform(-5, 20)) + 0.1 * smooth(1.0)
    fwd = speed + 0.3 * speed * smooth(1.0)
    side = smooth(cfg.strafe)
    vel = np.stack([fwd * np.cos(yaw) + side * np.sin(yaw),
                    fwd * np.sin(yaw) - side * np.cos(yaw), 0.05 * smooth(1.0)], 1)
    p0 = np.array([rng.uniform(-4.0, -2.5), rng.uniform(-1.0, 1.0), rng.uniform(0.5, 1.6)])
    pos = p0 + np.concatenate([np.zeros((1, 3)), np.cumsum(vel[:-1] * dt, 0)])
    return pos, yaw, pitch


def _scene(cfg: RoomConfig, rng: np.random.Generator, path: np.ndarray) -> _Scene:
    """Random objects ahead of the camera, none closer than 0.4 m to its path."""
    n = int(rng.integers(cfg.objects[0], cfg.objects[1] + 1))
    boxes, spheres = [], []
    tries = 0
    while len(boxes) + len(spheres) < n and tries < 50 * (n + 1):
        tries += 1
        centre = np.array([rng.uniform(-2.0, 5.5), rng.uniform(-4.0, 4.0), 0.0])
        if rng.uniform() < 0.7:
            size = np.exp(rng.uniform(np.log(0.15), np.log(1.6), 3))
            centre[2] = size[2] / 2 + (0 if rng.uniform() < 0.7 else rng.uniform(0, 1.5))
            lo, hi = centre - size / 2, centre + size / 2
            gap = np.linalg.norm(np.maximum(np.maximum(lo - path, path - hi), 0), axis=1)
            if gap.min() > 0.4:
                boxes.append((lo, hi, _Texture.draw(rng)))
        else:
            r = float(np.exp(rng.uniform(np.log(0.1), np.log(0.7))))
            centre[2] = r + (0 if rng.uniform() < 0.6 else rng.uniform(0, 1.5))
            if np.linalg.norm(path - centre, axis=1).min() > r + 0.4:
                spheres.append((centre, r, _Texture.draw(rng)))
    light = rng.normal(size=3)
    light[2] = abs(light[2]) + 0.5
    return _Scene(boxes, spheres, [_Texture.draw(rng) for _ in range(6)],
                  light / np.linalg.norm(light), float(rng.uniform(0.25, 0.6)))


def _pose(pos: np.ndarray, yaw: float, pitch: float) -> np.ndarray:
    """Camera-to-world (OpenCV axes; world z up) of a camera at ``pos`` looking along yaw,
    pitched down by ``pitch``."""
    f = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), -np.sin(pitch)])
    r = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    T = np.eye(4)
    T[:3, :3] = np.stack([r, np.cross(f, r), f], 1)
    T[:3, 3] = pos
    return T


def _cast(scene: _Scene, o: np.ndarray, d: np.ndarray):
    """Nearest hit of rays (o (3,), d (N, 3) with unit camera z): (t = depth z, colour)."""
    n = len(d)
    oo = np.broadcast_to(o, d.shape)
    t, axis, sign = _box_hits(oo, d, _ROOM[0], _ROOM[1], inside=True)
    owner = 2 * axis + (sign < 0)  # the room face: 0 -x wall .. 5 ceiling
    normal = np.zeros((n, 3))
    normal[np.arange(n), axis] = sign
    for i, (lo, hi, _) in enumerate(scene.boxes):
        tb, ab, sb = _box_hits(oo, d, lo, hi, inside=False)
        near = tb < t
        t, owner = np.where(near, tb, t), np.where(near, 6 + i, owner)
        nb = np.zeros((n, 3))
        nb[np.arange(n), ab] = sb
        normal[near] = nb[near]
    base = 6 + len(scene.boxes)
    for i, (c, r, _) in enumerate(scene.spheres):
        ts = _sphere_hits(oo, d, c, r)
        near = ts < t
        t, owner = np.where(near, ts, t), np.where(near, base + i, owner)
        p = o + ts[near, None] * d[near]
        normal[near] = (p - c) / r
    colour = np.zeros((n, 3))
    hit = o + t[:, None] * d
    for k in np.unique(owner):
        m = owner == k
        p, nrm = hit[m], normal[m]
        if k < 6:
            tex = scene.room[k]
        elif k < base:
            tex = scene.boxes[k - 6][2]
        else:
            tex = scene.spheres[k - base][2]
        ax = np.argmax(np.abs(nrm), axis=1)  # surface coordinates: the other two world axes
        u = np.where(ax == 0, p[:, 1], p[:, 0])
        v = np.where(ax == 2, p[:, 1], p[:, 2])
        shade = scene.ambient + (1 - scene.ambient) * np.maximum(nrm @ scene.light, 0)
        colour[m] = tex(u, v) * shade[:, None]
    return t, np.clip(colour, 0, 1)


def _rays(K: np.ndarray, w: int, h: int, T: np.ndarray, ss: int) -> np.ndarray:
    """World directions (N, 3) of ``ss`` x ``ss`` samples per pixel, camera z = 1."""
    off = (np.arange(ss) + 0.5) / ss - 0.5
    xs = (np.arange(w)[:, None] + off).ravel()
    ys = (np.arange(h)[:, None] + off).ravel()
    u, v = np.meshgrid(xs, ys)
    cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    return cam.reshape(-1, 3) @ T[:3, :3].T


def render_room(scene: _Scene, K: np.ndarray, T: np.ndarray, w: int, h: int,
                cfg: RoomConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) uint8 colour and (H, W) float32 depth [m] (0 unknown) of one view."""
    ss = cfg.supersample
    _, col = _cast(scene, T[:3, 3], _rays(K, w, h, T, ss))
    rgb = col.reshape(h, ss, w, ss, 3).mean((1, 3)) if ss > 1 else col.reshape(h, w, 3)
    # Camera z is 1 along every ray, and the rotation keeps lengths: t is the depth z.
    depth, _ = _cast(scene, T[:3, 3], _rays(K, w, h, T, 1))
    depth = depth.reshape(h, w)
    lo, hi = cfg.depth_range
    depth = np.where((depth >= lo) & (depth <= hi), depth, 0.0)
    if cfg.edge_dropout > 0:
        pad = np.pad(depth, 1, mode="edge")
        nb = np.stack([pad[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
                       for dy in (-1, 0, 1) for dx in (-1, 0, 1)])  # fmt: skip
        edge = (nb.max(0) - nb.min(0)) > 0.1 * np.maximum(depth, 1e-3)
        depth = np.where(edge & (rng.uniform(size=depth.shape) < cfg.edge_dropout), 0.0, depth)
    return (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8), depth.astype(np.float32)


def room_intrinsics(cfg: RoomConfig, rng: np.random.Generator) -> np.ndarray:
    """A pinhole K of a field of view drawn from ``cfg.hfov_deg`` (square pixels, centred)."""
    f = cfg.width / (2 * np.tan(np.deg2rad(rng.uniform(*cfg.hfov_deg)) / 2))
    return np.array([[f, 0, (cfg.width - 1) / 2], [0, f, (cfg.height - 1) / 2], [0, 0, 1]])


def generate_room(cfg: RoomConfig, out_dir: str | os.PathLike, progress: bool = True,
                  overwrite: bool = False) -> Path:
    """Renders one procedural room drive and writes it as a ``jaxcomp-sequence/1`` directory.

    Args:
      cfg: the RoomConfig.
      out_dir: the sequence directory (written atomically).
      progress: a tqdm bar over the frames.
      overwrite: replace an existing ``out_dir``.

    Returns:
      The sequence directory.
    """
    rng = np.random.default_rng(cfg.seed)
    K = room_intrinsics(cfg, rng)
    pos, yaw, pitch = _trajectory(cfg, rng)
    scene = _scene(cfg, rng, pos)
    cfg_json = {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(cfg).items()}  # fmt: skip
    meta = SequenceMeta(name=cfg.name or f"room-s{cfg.seed}", stage="unknown",
                        rate_hz=cfg.rate_hz, width=cfg.width, height=cfg.height, K=K,
                        depth_scale=1000.0, depth_range=cfg.depth_range,
                        T_base_camera=np.eye(4),
                        source={"generator": "jaxcomp.data.procedural", "config": cfg_json})
    out = Path(out_dir)
    with SequenceWriter(out, meta, overwrite=overwrite) as w:
        for i in tqdm(range(cfg.n_frames), desc=f"room {out.name}", unit="frame",
                      disable=not progress):  # fmt: skip
            T = _pose(pos[i], yaw[i], pitch[i])
            rgb, depth = render_room(scene, K, T, cfg.width, cfg.height, cfg, rng)
            w.add_frame(i / cfg.rate_hz, rgb, depth, T, 0.0, 0.0)
        w.close()
    return out
