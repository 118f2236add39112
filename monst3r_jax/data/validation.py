"""Procedural mask-validation scenes: varied camera motions and movers, rendered from seeds (numpy only).

Scene k of the set pairs a camera motion with a mover type (a Latin design, so that every camera motion
meets four mover types and every mover type four camera motions):

* cameras: ``orbit`` (around a room centre), ``walk`` (forward through a hall, or along a street when the
  seed says so), ``truck`` (sideways, slight pan), ``rotate`` (pure rotation about a fixed eye), ``static``
  (near-static handheld shake);
* movers: ``along_ray`` (towards / away from the camera), ``across`` (perpendicular to the view), ``thin``
  (a pole ~0.1 m wide), ``small`` (a ball sized to cover 1-3 % of the pixels), ``large`` (a box sized to cover
  30 %+), ``several`` (three at once).

Movers are placed relative to the camera at the first and last frame (distance along the horizontal view
direction, lateral offset) and move on the straight world line between, so they stay in view whatever the
camera does. ``small`` and ``large`` are rescaled until their mean per-frame coverage hits a target.

``split(k)`` is fixed by ``SPLIT_SEED``: per camera motion, two scenes for tuning and two held out.
Indices ``N_SCENES`` .. ``N_ALL - 1`` are extra tuning scenes (``TUNE_EXTRA``, always 'tune'; the split of the
first ``N_SCENES`` is unchanged by them): a large mover under each camera motion that the 20-scene tuning half
has no large mover for (it has one, val12, under the truck), then three more large movers (static, rotate, orbit
cameras: the cases where the first solve can follow the mover, `align.background`), seeds 5024-5026.
The conventions are the shared bench's (data/synthetic.py module docstring).

    scene = make_validation_scene(3)            # SyntheticScene, 24 frames at 144 x 256 by default
"""

from __future__ import annotations

import numpy as np

from monst3r_jax.data import camera_paths as paths
from monst3r_jax.data.synthetic import (
    Mover,
    Primitive,
    SceneSpec,
    SyntheticScene,
    cast,
    pixel_rays,
    random_texture,
    render_frame,
)

CAMERAS = ("orbit", "walk", "truck", "rotate", "static")
MOVERS = ("along_ray", "across", "thin", "small", "large", "several")
N_SCENES = 20
SPLIT_SEED = 20261224
SEED_BASE = 5000  # scene k renders from seed SEED_BASE + k (the bench scenes used other seeds)
SMALL_COVERAGE = (0.01, 0.03)
LARGE_COVERAGE = (0.30, 0.60)
TUNE_EXTRA = (("static", "large"), ("rotate", "large"), ("walk", "large"), ("orbit", "large"),
              ("static", "large"), ("rotate", "large"), ("orbit", "large"))
N_ALL = N_SCENES + len(TUNE_EXTRA)


def recipe(k: int) -> tuple[str, str]:
    """(camera motion, mover type) of scene k."""
    if not 0 <= k < N_ALL:
        raise ValueError(f"validation scene index must be in 0..{N_ALL - 1}, got {k}")
    if k >= N_SCENES:
        return TUNE_EXTRA[k - N_SCENES]
    n_cam = len(CAMERAS)
    return CAMERAS[k % n_cam], MOVERS[(k % n_cam + k // n_cam) % len(MOVERS)]


def split(k: int) -> str:
    """'tune' or 'held': per camera motion, a fixed-seed permutation of its scenes, first half tunes."""
    cam, _ = recipe(k)
    if k >= N_SCENES:
        return "tune"
    same = [m for m in range(N_SCENES) if recipe(m)[0] == cam]
    perm = np.random.default_rng([SPLIT_SEED, CAMERAS.index(cam)]).permutation(len(same))
    return "tune" if same.index(k) in set(perm[: len(same) // 2].tolist()) else "held"


def scene_name(k: int) -> str:
    cam, mov = recipe(k)
    return f"val{k:02d}_{cam}_{mov}"


# ---------------------------------------------------------------------------------------------- layouts
def _box(rng, kind, centre, half) -> Primitive:
    return Primitive(kind, np.asarray(centre, float), np.eye(3), np.asarray(half, float), False, random_texture(rng))


def _room(rng, half, n_boxes: int) -> tuple[list[Primitive], float]:
    """An axis-aligned room centred at the origin with furniture boxes along the side walls; floor y."""
    static = [_box(rng, "room", (0, 0, 0), half)]
    floor = half[1]
    for _ in range(n_boxes):
        h = rng.uniform(0.3, 0.7)
        x = rng.choice([-1, 1]) * (half[0] - rng.uniform(0.5, 1.0))
        z = rng.uniform(-half[2] + 1.0, half[2] - 1.0)
        static.append(_box(rng, "box", (x, floor - h, z), (rng.uniform(0.25, 0.5), h, rng.uniform(0.25, 0.6))))
    return static, floor


def _street(rng) -> tuple[list[Primitive], float]:
    static = [_box(rng, "room", (0, -8.4, 55.0), (6.0, 10.0, 62.0))]  # floor y = 1.6, walls x = ±6
    for k in range(6):
        side = 1 if k % 2 else -1
        static.append(_box(rng, "box", (side * 5.4, 0.1, 6.0 + 9 * k), (0.6, 1.5, rng.uniform(1, 3))))
    return static, 1.6


def _camera(kind: str, times: np.ndarray, rng) -> tuple[np.ndarray, list[Primitive], float, float]:
    """c2w (N, 4, 4), static primitives, floor y, distance scale of the movers."""
    U = rng.uniform
    out = []
    scale = 1.0
    if kind == "orbit":
        static, floor = _room(rng, (4.0, 1.5, 4.0), 3)
        th0, sweep = U(0, 2 * np.pi), rng.choice([-1, 1]) * U(0.6, 1.0)
        radius, height = U(2.6, 3.0), U(-0.4, 0.0)
        for t in times:
            th = th0 + sweep * t
            out.append(paths.look_at(np.array([radius * np.sin(th), height, radius * np.cos(th)]),
                                     np.array([0.0, 0.6, 0.0])))
    elif kind == "walk":
        street = rng.random() < 0.5
        static, floor = _street(rng) if street else _room(rng, (3.5, 1.5, 9.0), 6)
        scale = 1.6 if street else 1.0
        z0, dist, weave = (0.0, U(4.0, 7.0), U(0.3, 0.8)) if street else (-7.5, U(2.5, 4.0), U(0.1, 0.3))
        for t in times:
            eye = np.array([weave * np.sin(2 * np.pi * 0.8 * t), -0.02 * abs(np.sin(2 * np.pi * 3 * t)), z0 + dist * t])
            yaw = 0.1 * np.sin(2 * np.pi * 0.6 * t)
            out.append(paths.look_at(eye, eye + np.array([np.sin(yaw), 0.08, np.cos(yaw)])))
    elif kind == "truck":
        static, floor = _room(rng, (5.0, 1.5, 5.0), 4)
        x0, span, pan = U(-2.0, -1.5), U(2.5, 3.5), U(-0.15, 0.15)
        for t in times:
            eye = np.array([x0 + span * t, -0.1, -3.5])
            yaw = pan * (t - 0.5)
            out.append(paths.look_at(eye, eye + np.array([np.sin(yaw), 0.1, np.cos(yaw)])))
    elif kind == "rotate":
        static, floor = _room(rng, (4.0, 1.5, 4.0), 4)
        yaw0, sweep = U(-0.2, 0.2), rng.choice([-1, 1]) * U(0.5, 0.8)
        eye = np.array([0.0, -0.1, -1.0])
        for t in times:
            yaw = yaw0 + sweep * (t - 0.5)
            pitch = 0.1 + 0.05 * np.sin(2 * np.pi * t)
            out.append(paths.look_at(eye, eye + np.array([np.sin(yaw), pitch, np.cos(yaw)])))
    elif kind == "static":
        static, floor = _room(rng, (4.0, 1.5, 4.0), 3)
        shake = paths._smooth_noise(rng, times, 0.01)
        pan = U(-0.05, 0.05)
        for k, t in enumerate(times):
            eye = np.array([0.0, -0.1, -3.2]) + shake[k]
            yaw = pan * t + 0.005 * np.sin(2 * np.pi * 3 * t)
            out.append(paths.look_at(eye, eye + np.array([np.sin(yaw), 0.3, np.cos(yaw)])))
    else:
        raise ValueError(f"unknown validation camera {kind!r}; expected one of {CAMERAS}")
    return np.stack(out), static, floor, scale


# ----------------------------------------------------------------------------------------------- movers
def _rel_point(c2w: np.ndarray, dist: float, lateral: float) -> np.ndarray:
    """World (x, z) point at ``dist`` along the camera's horizontal view direction, ``lateral`` to its right."""
    fwd = c2w[:3, 2] * np.array([1.0, 0.0, 1.0])
    fwd /= np.linalg.norm(fwd)
    right = np.cross(paths.DOWN, fwd)
    return c2w[:3, 3] + dist * fwd + lateral * right


def _mover(rng, kind, size, c2w, floor, rel0, rel1, lift=0.0, bounce=0.0, spin=0.0) -> Mover:
    """Mover on the world line from the camera-relative point rel0 = (dist, lateral) at t = 0 to rel1 at t = 1,
    standing on the floor (centre ``lift`` above its resting height)."""
    size = np.asarray(size, float)
    p0, p1 = _rel_point(c2w[0], *rel0), _rel_point(c2w[-1], *rel1)
    half_y = size[0] if kind == "sphere" else size[1]
    y = floor - half_y - lift
    c0 = np.array([p0[0], y, p0[2]])
    vel = np.array([p1[0] - p0[0], 0.0, p1[2] - p0[2]])
    return Mover(kind=kind, size=size, c0=c0, vel=vel, amp=np.zeros(3), freq=1.0, phase=0.0, bounce=bounce,
                 bounce_freq=float(rng.uniform(1.5, 3.0)), spin=rng.normal(size=3) * spin, tex=random_texture(rng))


def _movers(kind: str, rng, c2w, floor, s: float) -> list[tuple[Mover, tuple | None]]:
    """Movers of one type with their coverage target range (None: unconstrained); s scales distances."""
    U = rng.uniform
    side = rng.choice([-1, 1])

    def along():
        d_far, d_near = s * U(3.8, 4.6), s * U(1.8, 2.3)
        lat = U(-0.4, 0.4) * s
        rel0, rel1 = ((d_far, lat), (d_near, lat)) if rng.random() < 0.5 else ((d_near, lat), (d_far, lat))
        return _mover(rng, "box", (U(0.25, 0.4), U(0.5, 0.8), U(0.25, 0.4)), c2w, floor, rel0, rel1, spin=0.3)

    def across():
        d, L = s * U(2.5, 3.5), s * U(0.9, 1.4)
        if rng.random() < 0.5:
            return _mover(rng, "sphere", [U(0.25, 0.4)], c2w, floor, (d, -side * L), (d, side * L),
                          lift=U(0.2, 0.6), spin=3.0)
        return _mover(rng, "box", (U(0.2, 0.35), U(0.4, 0.7), U(0.2, 0.35)), c2w, floor, (d, -side * L),
                      (d, side * L), spin=0.5)

    if kind == "along_ray":
        return [(along(), None)]
    if kind == "across":
        return [(across(), None)]
    if kind == "thin":
        d, L = s * U(2.5, 3.5), s * U(0.8, 1.2)
        w = U(0.04, 0.06)
        return [(_mover(rng, "box", (w, U(0.6, 0.8), w), c2w, floor, (d, -side * L), (d, side * L), spin=0.1), None)]
    if kind == "small":
        d, L = s * U(3.0, 4.5), s * U(0.8, 1.3)
        m = _mover(rng, "sphere", [0.2], c2w, floor, (d, -side * L), (d, side * L), lift=U(0.3, 0.8),
                   bounce=U(0.2, 0.4), spin=3.0)
        return [(m, SMALL_COVERAGE)]
    if kind == "large":
        d = s * U(1.7, 2.1)
        m = _mover(rng, "box", (U(0.6, 0.8), U(0.8, 1.0), 0.3), c2w, floor, (d, -side * U(0.2, 0.4) * s),
                   (d * U(0.85, 1.1), side * U(0.2, 0.4) * s), spin=0.05)
        return [(m, LARGE_COVERAGE)]
    if kind == "several":
        bouncer = _mover(rng, "sphere", [U(0.2, 0.3)], c2w, floor, (s * U(3.0, 4.0), side * U(0.8, 1.2) * s),
                         (s * U(3.0, 4.0), side * U(0.0, 0.4) * s), bounce=U(0.4, 0.7), spin=2.0)
        return [(along(), None), (across(), None), (bouncer, None)]
    raise ValueError(f"unknown validation mover type {kind!r}; expected one of {MOVERS}")


def _coverage(mover: Mover, static: list, c2w: np.ndarray, K: np.ndarray, times, H: int, W: int) -> float:
    """Mean per-frame fraction of (a sub-grid of) the pixels where the mover is the first hit."""
    st = max(1, min(H, W) // 36)
    vv, uu = np.mgrid[0:H:st, 0:W:st].astype(np.float64)
    light = np.array([0.0, -1.0, 0.0])
    cov = []
    for k, t in enumerate(times):
        o, d = pixel_rays(c2w[k], K, uu, vv)
        _, pid, _ = cast(static + [mover.at(t)], o, d, light, shade=False)
        cov.append(np.mean(pid == len(static)))
    return float(np.mean(cov))


def _fit_coverage(mover: Mover, target: float, floor: float, static, c2w, K, times, H, W) -> Mover:
    """Rescale the mover (about its floor contact) until its mean coverage is near ``target``."""
    for _ in range(4):
        cov = _coverage(mover, static, c2w, K, times, H, W)
        if cov > 0 and abs(cov / target - 1) < 0.08:
            break
        f = np.clip(np.sqrt(target / max(cov, 1e-4)), 0.5, 2.0)
        half_y = mover.size[0] if mover.kind == "sphere" else mover.size[1]
        lift = floor - half_y - mover.c0[1]
        size = mover.size * f
        new_half = size[0] if mover.kind == "sphere" else size[1]
        c0 = mover.c0.copy()
        c0[1] = floor - new_half - lift
        mover = Mover(mover.kind, size, c0, mover.vel, mover.amp, mover.freq, mover.phase, mover.bounce,
                      mover.bounce_freq, mover.spin, mover.tex)
    return mover


def make_validation_scene(k: int, n_frames: int = 24, H: int = 144, W: int = 256, ss: int = 2) -> SyntheticScene:
    """Render validation scene k (deterministic in k and the sizes). Depth is rounded to float16 values, as the
    bench stores it (the predictions are simulated from the stored depth)."""
    if n_frames < 2 or H < 8 or W < 8:
        raise ValueError(f"bad clip size n_frames={n_frames}, H={H}, W={W}")
    cam, mov = recipe(k)
    seed = SEED_BASE + k
    rng = np.random.default_rng(seed)
    times = np.linspace(0.0, 1.0, n_frames)
    c2w, static, floor, s = _camera(cam, times, rng)
    f = float(rng.uniform(0.7, 0.9) * W)
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    movers = []
    for m, cov in _movers(mov, rng, c2w, floor, s):
        if cov is not None:
            m = _fit_coverage(m, float(np.mean(cov)), floor, static, c2w, K, times, H, W)
        movers.append(m)
    spec = SceneSpec(static=tuple(static), movers=tuple(movers))
    rgb = np.zeros((n_frames, H, W, 3), np.uint8)
    depth = np.zeros((n_frames, H, W), np.float32)
    pid = np.zeros((n_frames, H, W), np.int16)
    for i, t in enumerate(times):
        rgb[i], d, pid[i] = render_frame(spec.primitives(t), c2w[i], K, H, W, ss=ss)
        depth[i] = d.astype(np.float16)
    return SyntheticScene(name=scene_name(k), rgb=rgb, depth=depth, dynamic_mask=pid >= len(static), prim_id=pid,
                          c2w=c2w, K=K, times=times, spec=spec, seed=seed)
