"""Procedural indoor-scene renderer standing in for NYU Depth v2 frames.

Pure numpy, fully vectorised ray casting of a random box-shaped room with a few
box-shaped pieces of furniture, seen from a random hand-held-like camera with the
NYU Kinect intrinsics.  Each call returns

* ``rgb``   -- uint8 (H, W, 3) textured, Lambert-shaded image (depth cues: shading
  falloff, texture perspective, occlusion edges, a little fog),
* ``depth`` -- float32 (H, W) exact metric z-depth (camera-frame z, as a Kinect
  measures it, not Euclidean ray length); no holes, all > 0,
* ``raw``   -- float32 (H, W) Kinect-like raw depth: noisy, 1 mm quantised, with
  0 marking missing pixels (occlusion shadows, out-of-range, grazing angles,
  dropout blobs).

Everything is drawn from ``np.random.default_rng(seed)``: a seed always gives
byte-identical output.  World frame: x, y horizontal, z up; the room spans
``[0, W] x [0, D] x [0, H]``.  Camera frame: x right, y down, z forward.
"""
import numpy as np

# render_scene is the renderer; the camera, the ray cast and the Kinect model are public for tests/test_render.py
__all__ = ["NYU_INTRINSICS", "render_scene", "intrinsics", "camera_rotation", "ray_dirs", "cast", "kinect_raw",
           "KINECT_BASELINE", "FLOOR", "CEIL", "WALL0", "BOX0"]

NYU_INTRINSICS = dict(fx=518.8579, fy=519.4696, cx=325.5824, cy=253.7362)  # NYU Kinect camera

KINECT_BASELINE = 0.075       # m, IR projector <-> IR camera; sets occlusion-shadow width
_MIN_RANGE, _MAX_RANGE = 0.5, 8.0
_JUMP = 0.1                     # m, neighbour depth jump treated as a discontinuity
FLOOR, CEIL, WALL0, BOX0 = 0, 1, 2, 6   # surface ids: walls 2..5, boxes 6..


def intrinsics(height, width):
    """NYU intrinsics rescaled from the native 480x640 to (height, width)."""
    sx, sy = width / 640.0, height / 480.0
    k = NYU_INTRINSICS
    return k["fx"] * sx, k["fy"] * sy, k["cx"] * sx, k["cy"] * sy


def camera_rotation(yaw, pitch, roll):
    """Camera-to-world rotation (columns = camera x/right, y/down, z/forward in world)."""
    fwd = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), -np.sin(pitch)])
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    right, down = (np.cos(roll) * right + np.sin(roll) * down,
                   -np.sin(roll) * right + np.cos(roll) * down)
    return np.stack([right, down, fwd], axis=1)


def ray_dirs(rot, height, width):
    """World ray directions (3, H*W) with camera-frame z component 1, so the ray parameter t is z-depth."""
    fx, fy, cx, cy = intrinsics(height, width)
    u = (np.arange(width) - cx) / fx
    v = (np.arange(height) - cy) / fy
    d_cam = np.stack([np.broadcast_to(u[None, :], (height, width)),
                      np.broadcast_to(v[:, None], (height, width)),
                      np.ones((height, width))]).reshape(3, -1)
    return rot @ d_cam


def _slabs(origin, inv, lo, hi):
    """Per-axis slab entry/exit ray parameters (3, N) for an axis-aligned box; inv = 1/direction."""
    t1 = (np.asarray(lo, np.float32) - origin)[:, None] * inv
    t2 = (np.asarray(hi, np.float32) - origin)[:, None] * inv
    return np.minimum(t1, t2), np.maximum(t1, t2)


def cast(origin, dirs, room, boxes):
    """Nearest hit of rays (origin inside ``room``) with room interior and boxes.

    Returns t (N,) (= z-depth for `ray_dirs` directions), surface id (N,),
    hit axis (N,) and the unit normal (3, N) of the face hit, facing the camera.
    """
    origin = np.asarray(origin, np.float32)
    dirs = dirs.astype(np.float32)
    n = dirs.shape[1]
    with np.errstate(divide="ignore"):
        inv = 1.0 / np.where(dirs == 0, np.float32(1e-12), dirs)
    # 1. Room: we are inside, so the hit is the exit distance (min of slab exits).
    _, tmax = _slabs(origin, inv, (0.0, 0.0, 0.0), room)
    axis = np.argmin(tmax, axis=0)
    t = np.take_along_axis(tmax, axis[None], 0)[0]
    positive = np.take_along_axis(dirs, axis[None], 0)[0] > 0
    surf = np.where(axis == 2, np.where(positive, CEIL, FLOOR), WALL0 + 2 * axis + positive)
    # 2. Boxes: entry distance where the slabs overlap in front of the camera and
    #    nearer than anything found so far; the entry axis is the face hit.
    for k, (lo, hi) in enumerate(boxes):
        tmin, tmax = _slabs(origin, inv, lo, hi)
        t_near = tmin.max(axis=0)
        hit = np.flatnonzero((t_near < tmax.min(axis=0)) & (t_near > 1e-6) & (t_near < t))
        t[hit] = t_near[hit]
        surf[hit] = BOX0 + k
        axis[hit] = np.argmax(tmin[:, hit], axis=0)
    # 3. Face normal opposes the ray along the hit axis (room faces point inward).
    normal = np.zeros((3, n), np.float32)
    idx = np.arange(n)
    normal[axis, idx] = -np.sign(dirs[axis, idx])
    return t, surf, axis, normal


def _hash(i, j, salt):
    """Deterministic pseudo-random value in [0, 1) per integer lattice cell (uint32 integer mixing)."""
    h = (np.asarray(i).astype(np.int64).astype(np.uint32) * np.uint32(0x27D4EB2D)
         ^ np.asarray(j).astype(np.int64).astype(np.uint32) * np.uint32(0x165667B1)) + np.uint32(salt * 7919)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(2.0 ** -24)


def _value_noise(x, y, salt):
    """Smooth 2-D value noise in [0, 1) with unit cell size."""
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = x - ix, y - iy
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    a, b = _hash(ix, iy, salt), _hash(ix + 1, iy, salt)
    c, d = _hash(ix, iy + 1, salt), _hash(ix + 1, iy + 1, salt)
    return (a + (b - a) * fx) * (1 - fy) + (c + (d - c) * fx) * fy


def _albedo(p, surf, axis, scene):
    """Per-pixel base colour (N, 3) with procedural textures from the world hit point p (3, N)."""
    x, y, z = p
    col = np.empty((p.shape[1], 3), np.float32)
    # 1. Floor: wooden planks (per-plank tint, staggered joints, grain) or checker tiles.
    m = surf == FLOOR
    fx_, fy_ = (x[m], y[m]) if scene["plank_dir"] == 0 else (y[m], x[m])
    if scene["floor_tiles"]:
        s = 0.5
        check = (np.floor(fx_ / s) + np.floor(fy_ / s)) % 2
        grout = (np.minimum(fx_ % s, fy_ % s) < 0.012)
        shade = (0.8 + 0.3 * check) * np.where(grout, 0.55, 1.0)
    else:
        w, length = 0.18, 1.3
        row = np.floor(fy_ / w)
        along = fx_ + _hash(row, 0, 3.0) * length
        plank = np.floor(along / length)
        gap = ((fy_ % w) < 0.01) | ((along % length) < 0.01)
        grain = 1 + 0.08 * np.sin(along * 37.0 + 6 * _hash(row, plank, 5.0))
        shade = (0.7 + 0.45 * _hash(row, plank, 1.0)) * grain * np.where(gap, 0.5, 1.0)
    col[m] = scene["floor_rgb"] * shade[:, None]
    # 2. Walls: wallpaper stripes or blotchy paint along the wall, dark skirting board.
    for wall in range(4):
        m = surf == WALL0 + wall
        h = y[m] if wall < 2 else x[m]
        if scene["wall_stripes"]:
            pat = 0.88 + 0.12 * (np.sin(h * 2 * np.pi / scene["stripe"]) > 0)
        else:
            pat = 0.8 + 0.3 * _value_noise(h * 3.0, z[m] * 3.0, 10.0 + wall)
        base = scene["wall_rgb"] * scene["wall_tint"][wall]
        c = base * pat[:, None]
        for h0, h1, z0, z1, rgb in scene["wall_rects"][wall]:   # doors, posters, windows
            inside = (h > h0) & (h < h1) & (z[m] > z0) & (z[m] < z1)
            frame = inside & ((h < h0 + 0.05) | (h > h1 - 0.05) | (z[m] > z1 - 0.05) | (z[m] < z0 + 0.05))
            c[inside] = rgb
            c[frame] = 0.3 * rgb
        c[z[m] < 0.1] = 0.35 * base                       # skirting board
        col[m] = c
    # 3. Ceiling: off-white with faint noise.
    m = surf == CEIL
    col[m] = np.array([0.9, 0.9, 0.88]) * (0.92 + 0.08 * _value_noise(x[m] * 2, y[m] * 2, 20.0))[:, None]
    # 4. Boxes: per-box colour and pattern (3-D checker, drawer stripes or wood grain), lighter top.
    for k, (lo, hi) in enumerate(scene["boxes"]):
        m = surf == BOX0 + k
        bx, by, bz = x[m], y[m], z[m]
        kind, f = scene["box_pattern"][k], scene["box_freq"][k]
        if kind == 0:
            pat = 0.75 + 0.35 * ((np.floor(bx * f) + np.floor(by * f) + np.floor(bz * f)) % 2)
        elif kind == 1:
            pat = np.where(((bz - lo[2]) * f) % 1 < 0.08, 0.45, 1.0)
        else:
            pat = 0.85 + 0.15 * np.sin((bx + by) * 25 + 4 * _value_noise(bx * 4, bz * 4, 30.0 + k))
        top = np.where(axis[m] == 2, 1.15, 1.0)
        col[m] = scene["box_rgb"][k] * (pat * top)[:, None]
    return np.clip(col, 0, 1)


def _occluded(light, p, boxes):
    """True where the segment light -> p (3, N) passes through a box before reaching p."""
    with np.errstate(divide="ignore"):
        seg = p - light[:, None]
        inv = 1.0 / np.where(seg == 0, np.float32(1e-12), seg)
    dark = np.zeros(p.shape[1], bool)
    for lo, hi in boxes:
        tmin, tmax = _slabs(light, inv, lo, hi)
        t_near = tmin.max(axis=0)
        dark |= (t_near < tmax.min(axis=0)) & (t_near > 0) & (t_near < 0.999)
    return dark


def _shade(p, normal, albedo, depth, scene):
    """Lambert shading from point lights with inverse-square-like falloff, ambient and fog."""
    light = np.full(p.shape[1], scene["ambient"], np.float32)
    for i, (pos, power) in enumerate(scene["lights"]):
        to_l = pos.astype(np.float32)[:, None] - p
        dist = np.sqrt((to_l ** 2).sum(0))
        lambert = np.maximum((normal * to_l).sum(0) / dist, 0.0) / (1.0 + (dist / 2.5) ** 2)
        if i == 0:      # furniture casts hard shadows from the main light
            lambert *= ~_occluded(pos.astype(np.float32), p, scene["boxes"])
        light += power * lambert
    rad = albedo * light[:, None]
    rad *= np.float32(0.85 / max(np.percentile(rad[::7].max(1), 97), 1e-6))  # auto exposure (subsampled)
    fog = np.exp(-depth / np.float32(scene["fog_len"]))[:, None]  # depth cue: distant = hazier
    rad = rad * fog + scene["fog_rgb"].astype(np.float32) * (1 - fog)
    return np.sqrt(np.clip(rad, 0, 1))   # ~gamma 2


def kinect_raw(depth, surf, axis, cos_inc, fx, scene, rng):
    """Kinect-like raw depth: axial noise, 1 mm quantisation and holes (0)."""
    h, w = depth.shape
    # 1. Axial noise (Nguyen et al. 2012 model), clipped at 3 sigma, then 1 mm steps.
    sigma = 0.0012 + 0.0019 * (depth - 0.4) ** 2
    noise = np.clip(rng.standard_normal((h, w), np.float32), -3, 3)
    raw = np.round((depth + sigma * noise) * 1000) / 1000
    hole = (depth < _MIN_RANGE) | (depth > _MAX_RANGE)
    # 2. Discontinuities: a 1-px unreliable band on both sides of every jump ...
    jx = np.abs(np.diff(depth, axis=1)) > _JUMP
    jy = np.abs(np.diff(depth, axis=0)) > _JUMP
    hole[:, :-1] |= jx
    hole[:, 1:] |= jx
    hole[:-1] |= jy
    hole[1:] |= jy
    # ... plus a one-sided projector shadow on the background left of a nearer
    # object; its width is the disparity difference fx*b*(1/z_near - 1/z_far).
    near, far = depth[:, 1:], depth[:, :-1]
    edge = (far - near) > _JUMP
    shadow_px = np.ceil(fx * KINECT_BASELINE * (1 / near - 1 / far))
    kmax = max(2, int(0.03 * w))
    for s in range(kmax):
        hole[:, : w - 1 - s] |= (edge & (shadow_px > s))[:, s:]
    # 3. Grazing incidence returns no speckle pattern.
    hole |= cos_inc < 0.08
    # 4. Dropouts: one "dark/specular" box face (ragged), random ellipses, sparse speckle.
    if scene["dark_face"] is not None:
        k, ax = scene["dark_face"]
        vv, uu = np.mgrid[0:h, 0:w] / max(h, w) * 12
        hole |= (surf == BOX0 + k) & (axis == ax) & (_value_noise(uu, vv, 40.0) > 0.3)
    vv, uu = np.mgrid[0:h, 0:w]
    for cu, cv, ru, rv in scene["blobs"]:
        hole |= ((uu / w - cu) / ru) ** 2 + ((vv / h - cv) / rv) ** 2 < 1
    hole |= rng.random((h, w), np.float32) < 0.002 + 0.03 * (depth / _MAX_RANGE) ** 3
    # 5. Invalid band at the left border where projector and camera views do not overlap.
    hole[:, : max(1, round(0.0125 * w))] = True
    return np.where(hole, 0.0, raw).astype(np.float32)


def _sample_scene(rng):
    """Draw room, furniture, camera, lights and material parameters."""
    room = np.array([rng.uniform(3, 7), rng.uniform(3, 7), rng.uniform(2.4, 3.2)])
    cam = np.array([rng.uniform(0.6, room[0] - 0.6), rng.uniform(0.6, room[1] - 0.6), rng.uniform(1.0, 1.8)])
    boxes, n_boxes, tries = [], rng.integers(2, 7), 0
    while len(boxes) < n_boxes:            # rejection: keep >= 0.9 m between camera and furniture,
        tries += 1                         # shrinking the furniture if the room is crowded
        size = rng.uniform(0.3, max(0.3, 2.0 - tries / 200), 3)
        lo = np.array([rng.uniform(0, room[0] - size[0]), rng.uniform(0, room[1] - size[1]), 0.0])
        if rng.random() < 0.5:             # half of the furniture stands against a wall
            a = rng.integers(2)
            lo[a] = 0.0 if rng.random() < 0.5 else room[a] - size[a]
        hi = lo + size
        gap = np.maximum(np.maximum(lo[:2] - cam[:2], cam[:2] - hi[:2]), 0)
        if np.hypot(*gap) > 0.9:
            boxes.append((lo, hi))
    # People point the camera into the open room: probe 8 headings at the chosen pitch
    # with single rays and pick one of the 3 with the farthest view.
    pitch = rng.uniform(0.15, 0.45)
    yaws = rng.uniform(0, 2 * np.pi) + np.arange(8) * np.pi / 4
    probe = np.stack([np.cos(pitch) * np.cos(yaws), np.cos(pitch) * np.sin(yaws), np.full(8, -np.sin(pitch))])
    far = np.argsort(cast(cam, probe, room, boxes)[0])[-3:]
    yaw = yaws[rng.choice(far)] + rng.normal(0, 0.15)
    wall_rects = []                      # 0-2 doors / posters per wall, in along-wall coordinates
    for length in (room[1], room[1], room[0], room[0]):
        rects = []
        for _ in range(rng.integers(0, 3)):
            wd, z0, z1 = ((0.9, 0.0, 2.05) if rng.random() < 0.3 else
                          (rng.uniform(0.4, 1.4), rng.uniform(0.8, 1.2), rng.uniform(1.5, 2.2)))
            h0 = rng.uniform(0.1, max(length - wd - 0.1, 0.2))
            rects.append((h0, h0 + wd, z0, z1, rng.uniform(0.1, 0.9, 3).astype(np.float32)))
        wall_rects.append(rects)
    lights = [(np.array([rng.uniform(0.3, room[0] - 0.3), rng.uniform(0.3, room[1] - 0.3), room[2] - 0.25]),
               rng.uniform(0.6, 1.4)) for _ in range(rng.integers(1, 3))]
    return dict(
        room=room, cam=cam, boxes=boxes, lights=lights, wall_rects=wall_rects,
        yaw=yaw, pitch=pitch, roll=rng.normal(0, 0.03),
        floor_rgb=rng.uniform(0.25, 0.75, 3), floor_tiles=rng.random() < 0.3, plank_dir=rng.integers(2),
        wall_rgb=rng.uniform(0.45, 0.95, 3), wall_tint=rng.uniform(0.8, 1.1, (4, 3)),
        wall_stripes=rng.random() < 0.5, stripe=rng.uniform(0.1, 0.4),
        box_rgb=rng.uniform(0.1, 0.9, (len(boxes), 3)), box_pattern=rng.integers(0, 3, len(boxes)),
        box_freq=rng.uniform(2, 6, len(boxes)),
        ambient=rng.uniform(0.2, 0.4), fog_len=rng.uniform(15, 30), fog_rgb=rng.uniform(0.5, 0.8) * np.ones(3),
        dark_face=(int(rng.integers(len(boxes))), int(rng.integers(3))) if rng.random() < 0.5 else None,
        blobs=[(rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.02, 0.08), rng.uniform(0.02, 0.08))
               for _ in range(rng.integers(1, 5))],
    )


def render_scene(seed: int, height: int = 480, width: int = 640) -> dict:
    """Render one random indoor scene.

    Returns ``{"rgb": uint8 (H,W,3), "depth": float32 (H,W) exact metric z-depth in
    metres (no holes, all > 0), "raw": float32 (H,W) Kinect-like raw depth, 0 = missing}``.
    """
    rng = np.random.default_rng(seed)
    scene = _sample_scene(rng)
    rot = camera_rotation(scene["yaw"], scene["pitch"], scene["roll"])
    dirs = ray_dirs(rot, height, width)
    t, surf, axis, normal = cast(scene["cam"], dirs, scene["room"], scene["boxes"])
    p = scene["cam"].astype(np.float32)[:, None] + dirs.astype(np.float32) * t
    cos_inc = np.abs((normal * dirs).sum(0)) / np.sqrt((dirs ** 2).sum(0)).astype(np.float32)
    col = _shade(p, normal, _albedo(p, surf, axis, scene), t, scene)
    noise = rng.standard_normal((height, width, 3), np.float32)       # sensor noise, ~2 grey levels
    rgb = col.reshape(height, width, 3) * 255 + 2.0 * noise
    depth = t.reshape(height, width)
    raw = kinect_raw(depth, surf.reshape(height, width), axis.reshape(height, width),
                      cos_inc.reshape(height, width), intrinsics(height, width)[0], scene, rng)
    return {"rgb": np.clip(np.round(rgb), 0, 255).astype(np.uint8),
            "depth": depth.astype(np.float32), "raw": raw}
