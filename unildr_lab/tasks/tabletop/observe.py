"""Observations of a tabletop scene: a front RGB image, a coloured point cloud, robot state.

- :func:`render` ray-casts a pinhole camera in front of the table (on the ``y < 0``
  side, looking down at about 45 degrees). Every pixel's ray is intersected with the
  floor plane (table, pads, soft vertical shadows) and with axis-aligned boxes (blocks
  in the world frame, gripper parts in the gripper frame); the nearest hit wins. Faces
  are shaded by their normal (top brightest), which is enough to read heights.
- :func:`point_cloud` samples a fixed number of points on the table, the pads, the
  visible surfaces of every block (top and four sides) and the gripper, as an ideal
  fused multi-view depth camera would see them; xyz in table units, rgb the albedo.
- :func:`robot_state` is the proprioceptive 8-vector.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from .scene import HALF, PAD_SIZE, PALETTE, Scene, rot_z

__all__ = ["STATE_DIM", "gripper_boxes", "point_cloud", "render", "robot_state"]

STATE_DIM = 8
EYE = np.array([0.5, -0.62, 0.78])  # camera centre
LOOK_AT = np.array([0.5, 0.42, 0.0])
FOV_DEG = 52.0

TABLE_RGB = np.array([0.62, 0.62, 0.60], dtype=np.float32)
FLOOR_RGB = np.array([0.28, 0.24, 0.22], dtype=np.float32)  # floor around the table
SKY_RGB = np.array([0.80, 0.86, 0.92], dtype=np.float32)
GRIPPER_RGB = np.array([0.14, 0.14, 0.16], dtype=np.float32)
FINGER_RGB = np.array([0.05, 0.05, 0.06], dtype=np.float32)
FACE_SHADE = np.array([0.72, 0.86, 1.0], dtype=np.float32)  # x-, y-, z-facing faces
PAD_TINT = 0.8  # pads are drawn as 80 % colour, 20 % table so a block on its pad stands out


def gripper_boxes(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gripper parts as boxes in the gripper frame (origin at the grasp point, x across the
    fingers): returns ``lo (G, 3)``, ``hi (G, 3)``, ``rgb (G, 3)``.

    Parts: two fingers (their gap is wide when open, block-wide when holding, nearly
    shut when closed on nothing), a palm and a short wrist stem.
    """
    if scene.gripper_open:
        sep = 0.058
    elif scene.holding:
        sep = HALF + 0.008
    else:
        sep = 0.011
    fx, fy = 0.008, 0.016  # finger half sizes
    lo = np.array(
        [
            [-sep - fx, -fy, -0.03],  # left finger
            [sep - fx, -fy, -0.03],  # right finger
            [-sep - fx, -0.02, 0.035],  # palm
            [-0.012, -0.012, 0.055],  # wrist stem
        ]
    )  # (G, 3)
    hi = np.array(
        [
            [-sep + fx, fy, 0.035],
            [sep + fx, fy, 0.035],
            [sep + fx, 0.02, 0.055],
            [0.012, 0.012, 0.16],
        ]
    )  # (G, 3)
    rgb = np.stack([FINGER_RGB, FINGER_RGB, GRIPPER_RGB, GRIPPER_RGB])  # (G, 3)
    return lo, hi, rgb


@lru_cache(maxsize=8)
def _rays(size: int) -> np.ndarray:
    """Unit ray directions (size*size, 3) of the camera, row-major from the top-left pixel."""
    fwd = LOOK_AT - EYE
    fwd = fwd / np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right = right / np.linalg.norm(right)
    up = np.cross(right, fwd)
    half = np.tan(np.radians(FOV_DEG) / 2)
    c = (np.arange(size) + 0.5) / size * 2 - 1  # (S,) pixel centres in [-1, 1]
    u, v = np.meshgrid(c, -c)  # (S, S) each; v is +1 at the top row
    d = fwd + half * (u[..., None] * right + v[..., None] * up)  # (S, S, 3)
    d = d.reshape(-1, 3)  # (P, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    d[np.abs(d) < 1e-12] = 1e-12  # no exact zeros: the slab test divides by them
    d.setflags(write=False)
    return d


def _hit_boxes(origin, dirs, lo, hi):
    """Slab test of rays against boxes.

    origin (3,), dirs (P, 3), lo/hi (B, 3) -> ``t (P, B)`` (inf where missed) and
    ``axis (P, B)``, the axis of the entered face (0: x, 1: y, 2: z).
    """
    inv = 1.0 / dirs  # (P, 3)
    t1 = (lo[None] - origin) * inv[:, None]  # (P, B, 3)
    t2 = (hi[None] - origin) * inv[:, None]  # (P, B, 3)
    tmin = np.minimum(t1, t2)  # (P, B, 3)
    near = tmin.max(-1)  # (P, B)
    far = np.maximum(t1, t2).min(-1)  # (P, B)
    hit = (near <= far) & (near > 0)
    return np.where(hit, near, np.inf), tmin.argmax(-1)


def render(scene: Scene, size: int = 32) -> np.ndarray:
    """Front-view RGB image of the scene: ``(size, size, 3)`` uint8."""
    if not isinstance(scene, Scene):
        raise ValueError(f"render: scene must be a Scene, got {type(scene).__name__}")
    if isinstance(size, bool) or not isinstance(size, int | np.integer) or not 8 <= size <= 512:
        raise ValueError(f"render: size must be an int in [8, 512], got {size!r}")
    dirs = _rays(int(size))  # (P, 3)
    # floor plane z = 0: table, pads and shadows
    t_floor = np.where(dirs[:, 2] < 0, -EYE[2] / dirs[:, 2], np.inf)  # (P,)
    xy = EYE[:2] + dirs[:, :2] * np.minimum(t_floor, 1e3)[:, None]  # (P, 2)
    on_table = (xy >= 0).all(1) & (xy <= 1).all(1) & np.isfinite(t_floor)  # (P,)
    rgb = np.where(on_table[:, None], TABLE_RGB, FLOOR_RGB)  # (P, 3)
    rgb[~np.isfinite(t_floor)] = SKY_RGB
    if scene.n_pads:
        inside = (np.abs(xy[:, None] - scene.pad_pos[None]) <= PAD_SIZE / 2).all(-1)  # (P, M)
        which = inside.argmax(1)  # (P,)
        pad_rgb = PAD_TINT * PALETTE[scene.pad_colour[which]] + (1 - PAD_TINT) * TABLE_RGB
        rgb = np.where(inside.any(1)[:, None], pad_rgb, rgb)  # (P, 3)
    # soft shadows straight below blocks and the gripper: a cue for their height
    casters = np.concatenate([scene.block_pos, scene.gripper_pos[None]])  # (N + 1, 3)
    radius = np.r_[np.full(scene.n_blocks, HALF * 1.15), 0.035]  # (N + 1,)
    d2 = ((xy[:, None] - casters[None, :, :2]) ** 2).sum(-1)  # (P, N + 1)
    shade = np.where(d2 < radius**2, 0.55 + 0.45 * np.minimum(casters[:, 2] / 0.4, 1), 1.0)
    rgb = rgb * shade.min(1)[:, None]  # (P, 3)
    # blocks (world frame) and gripper parts (gripper frame: rotate the rays instead)
    block_t, block_ax = _hit_boxes(EYE, dirs, scene.block_pos - HALF, scene.block_pos + HALF)
    r = rot_z(scene.gripper_yaw)
    g_lo, g_hi, g_rgb = gripper_boxes(scene)
    grip_t, grip_ax = _hit_boxes((EYE - scene.gripper_pos) @ r, dirs @ r, g_lo, g_hi)
    t = np.concatenate([block_t, grip_t], 1)  # (P, N + G)
    ax = np.concatenate([block_ax, grip_ax], 1)  # (P, N + G)
    box_rgb = np.concatenate([PALETTE[scene.block_colour], g_rgb])  # (N + G, 3)
    k = t.argmin(1)  # (P,) nearest box
    rows = np.arange(len(dirs))
    t_box = t[rows, k]  # (P,)
    lit = box_rgb[k] * FACE_SHADE[ax[rows, k]][:, None]  # (P, 3)
    rgb = np.where((t_box < t_floor)[:, None], lit, rgb)  # (P, 3)
    img = (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)
    return img.reshape(size, size, 3)


def _sample_box_surface(rng, lo, hi, n):
    """n points (n, 3) uniform over the top and four sides of the box ``[lo, hi]`` (3,)."""
    ext = hi - lo  # (3,)
    areas = np.array([ext[0] * ext[1], *(2 * [ext[1] * ext[2]]), *(2 * [ext[0] * ext[2]])])
    face = rng.choice(5, size=n, p=areas / areas.sum())  # (n,) top, -x, +x, -y, +y
    p = lo + rng.random((n, 3)) * ext  # (n, 3)
    p[face == 0, 2] = hi[2]
    p[face == 1, 0], p[face == 2, 0] = lo[0], hi[0]
    p[face == 3, 1], p[face == 4, 1] = lo[1], hi[1]
    return p


def point_cloud(scene: Scene, n_points: int = 256, seed: int = 0) -> np.ndarray:
    """Coloured points ``(n_points, 6)`` float32: xyz (table units) and rgb in [0, 1].

    The budget is split by fixed weights (table 3, each pad 1, each block 2, gripper 2;
    the rounding remainder goes to the table), so small objects are always represented;
    table points inside a pad take the pad's colour. Points are then shuffled.
    Deterministic given ``(scene, n_points, seed)``.
    """
    if not isinstance(scene, Scene):
        raise ValueError(f"point_cloud: scene must be a Scene, got {type(scene).__name__}")
    if isinstance(n_points, bool) or not isinstance(n_points, int | np.integer) or n_points < 16:
        raise ValueError(f"point_cloud: n_points must be an int >= 16, got {n_points!r}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"point_cloud: seed must be a non-negative int, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    weights = np.r_[np.ones(scene.n_pads), np.full(scene.n_blocks, 2.0), 2.0]  # pads, blocks, g
    counts = np.floor(n_points * weights / (weights.sum() + 3.0)).astype(int)
    n_table = n_points - counts.sum()
    pts, cols = [], []
    table = np.c_[rng.random((n_table, 2)), np.zeros(n_table)]  # (n_table, 3)
    table_rgb = np.tile(TABLE_RGB, (n_table, 1))
    for m in range(scene.n_pads):
        inside = (np.abs(table[:, :2] - scene.pad_pos[m]) <= PAD_SIZE / 2).all(1)
        table_rgb[inside] = PALETTE[scene.pad_colour[m]]
    pts.append(table)
    cols.append(table_rgb)
    for m in range(scene.n_pads):
        c = counts[m]
        xy = scene.pad_pos[m] + (rng.random((c, 2)) - 0.5) * PAD_SIZE  # (c, 2)
        pts.append(np.c_[xy, np.zeros(c)])
        cols.append(np.tile(PALETTE[scene.pad_colour[m]], (c, 1)))
    for i in range(scene.n_blocks):
        c = counts[scene.n_pads + i]
        b = scene.block_pos[i]
        pts.append(_sample_box_surface(rng, b - HALF, b + HALF, c))
        cols.append(np.tile(PALETTE[scene.block_colour[i]], (c, 1)))
    g_lo, g_hi, g_rgb = gripper_boxes(scene)
    part = rng.choice(len(g_lo), size=counts[-1])  # (c,) equal share per part
    local = np.concatenate([_sample_box_surface(rng, g_lo[j], g_hi[j], 1) for j in part])
    local = local.reshape(-1, 3)  # (c, 3), also when c == 0
    pts.append(scene.gripper_pos + local @ rot_z(scene.gripper_yaw).T)
    cols.append(g_rgb[part].reshape(-1, 3))
    cloud = np.c_[np.concatenate(pts), np.concatenate(cols)].astype(np.float32)  # (n, 6)
    return cloud[rng.permutation(n_points)]


def robot_state(scene: Scene) -> np.ndarray:
    """Proprioception ``(8,)`` float32:
    ``[x, y, z, sin yaw, cos yaw, open, holding, clearance]``.

    ``clearance`` is the height of the grasp point above the highest surface directly
    below it (the table, or the top of a block that is not held and lies under the point
    and below it): about 0.04 at a grasp on the table, small just before a place.
    """
    if not isinstance(scene, Scene):
        raise ValueError(f"robot_state: scene must be a Scene, got {type(scene).__name__}")
    g = scene.gripper_pos  # (3,)
    tops = scene.block_pos[:, 2] + HALF  # (N,)
    under = (np.abs(scene.block_pos[:, :2] - g[:2]) < HALF).all(1) & (tops <= g[2] + 1e-9)
    if scene.holding:
        under[scene.held] = False
    below = float(tops[under].max()) if under.any() else 0.0
    return np.array(
        [
            g[0],
            g[1],
            g[2],
            np.sin(scene.gripper_yaw),
            np.cos(scene.gripper_yaw),
            float(scene.gripper_open),
            float(scene.holding),
            g[2] - below,
        ],
        dtype=np.float32,
    )
