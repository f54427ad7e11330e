"""Observations of a tabletop scene: a front RGB image, a coloured point cloud, robot state.

- :func:`render` ray-casts a pinhole camera in front of the table (on the ``y < 0``
  side, 1.15 above the table, looking down at about 60 degrees). Every pixel's ray is
  intersected with the floor plane (table, pads, soft vertical shadows) and with
  axis-aligned boxes (blocks in the world frame, gripper parts in the gripper frame);
  the nearest hit wins. Faces are shaded by their normal (top brightest).
- :func:`point_cloud` samples a fixed number of points on the table, the pads, the
  visible surfaces of every block (top and four sides) and the gripper, as an ideal
  fused multi-view depth camera would see them; xyz in table units, rgb the albedo.
- :func:`robot_state` is the proprioceptive 8-vector.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .scene import HALF, MARKER_SIZE, MARKER_Z, PAD_SIZE, PALETTE, Scene, rot_z

__all__ = ["STATE_DIM", "gripper_boxes", "point_cloud", "render", "robot_state"]

STATE_DIM = 8
EYE = np.array([0.5, -0.3, 1.15])  # camera centre
LOOK_AT = np.array([0.5, 0.37, 0.0])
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


@dataclass(frozen=True)
class _Camera:
    """Scene-independent ray data for one image size (P = size * size pixels).

    dirs (3, P) unit ray directions, row-major from the top-left pixel; t_floor (P,)
    distance to the plane z = 0 (inf for rays that miss it); floor_xy (2, P) where they
    meet it; background (P, 3) the empty table, the floor around it and the sky.
    """

    dirs: np.ndarray
    t_floor: np.ndarray
    floor_xy: np.ndarray
    background: np.ndarray


@lru_cache(maxsize=8)
def _camera(size: int) -> _Camera:
    fwd = LOOK_AT - EYE
    fwd = fwd / np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right = right / np.linalg.norm(right)
    up = np.cross(right, fwd)
    half = np.tan(np.radians(FOV_DEG) / 2)
    c = (np.arange(size) + 0.5) / size * 2 - 1  # (S,) pixel centres in [-1, 1]
    u, v = np.meshgrid(c, -c)  # (S, S) each; v is +1 at the top row
    d = fwd + half * (u[..., None] * right + v[..., None] * up)  # (S, S, 3)
    d = d.reshape(-1, 3).T  # (3, P)
    d = d / np.linalg.norm(d, axis=0)
    d[np.abs(d) < 1e-12] = 1e-12  # no exact zeros: the slab test divides by them
    down = d[2] < 0
    t_floor = np.where(down, -EYE[2] / np.where(down, d[2], -1.0), np.inf)  # (P,)
    xy = EYE[:2, None] + d[:2] * np.where(down, t_floor, 0.0)  # (2, P)
    on_table = down & (xy >= 0).all(0) & (xy <= 1).all(0)  # (P,)
    bg = np.where(on_table[:, None], TABLE_RGB, FLOOR_RGB)  # (P, 3)
    bg[~down] = SKY_RGB
    for arr in (d, t_floor, xy, bg):
        arr.setflags(write=False)
    return _Camera(d, t_floor, xy, bg)


def _hit_boxes(origin, dirs, lo, hi):
    """Slab test of rays against axis-aligned boxes.

    origin (3,), dirs (3, P), lo/hi (B, 3) -> ``t (B, P)``, the entry distance (inf
    where missed), and ``shade (B, P)``, the brightness of the entered face.
    """
    inv = 1.0 / dirs  # (3, P)
    t_in, t_out = [], []
    for k in range(3):  # one slab per axis; (B, P) each
        t1 = (lo[:, k, None] - origin[k]) * inv[k]
        t2 = (hi[:, k, None] - origin[k]) * inv[k]
        t_in.append(np.minimum(t1, t2))
        t_out.append(np.maximum(t1, t2))
    near = np.maximum(np.maximum(t_in[0], t_in[1]), t_in[2])  # (B, P)
    far = np.minimum(np.minimum(t_out[0], t_out[1]), t_out[2])  # (B, P)
    hit = (near <= far) & (near > 0)
    shade = np.where(
        near == t_in[2], FACE_SHADE[2], np.where(near == t_in[1], FACE_SHADE[1], FACE_SHADE[0])
    )  # (B, P)
    return np.where(hit, near, np.inf), shade


def render(scene: Scene, size: int = 32) -> np.ndarray:
    """Front-view RGB image of the scene: ``(size, size, 3)`` uint8."""
    if not isinstance(scene, Scene):
        raise ValueError(f"render: scene must be a Scene, got {type(scene).__name__}")
    if isinstance(size, bool) or not isinstance(size, int | np.integer) or not 8 <= size <= 512:
        raise ValueError(f"render: size must be an int in [8, 512], got {size!r}")
    cam = _camera(int(size))
    fx, fy = cam.floor_xy  # (P,) each
    rgb = cam.background  # (P, 3)
    # pads on the table
    if scene.n_pads:
        px, py = scene.pad_pos[:, 0, None], scene.pad_pos[:, 1, None]  # (M, 1) each
        inside = (np.abs(fx - px) <= PAD_SIZE / 2) & (np.abs(fy - py) <= PAD_SIZE / 2)  # (M, P)
        pad_rgb = PAD_TINT * PALETTE[scene.pad_colour] + (1 - PAD_TINT) * TABLE_RGB  # (M, 3)
        rgb = np.where(inside.any(0)[:, None], pad_rgb[inside.argmax(0)], rgb)  # (P, 3)
        marked = scene.pad_marker >= 0  # (M,) relay markers: full colour of the pad they name
        if marked.any():
            mx, my = px[marked], py[marked]
            on = (np.abs(fx - mx) <= MARKER_SIZE / 2) & (np.abs(fy - my) <= MARKER_SIZE / 2)  # (M', P)
            mark_rgb = PALETTE[scene.pad_colour[scene.pad_marker[marked]]]  # (M', 3)
            rgb = np.where(on.any(0)[:, None], mark_rgb[on.argmax(0)], rgb)  # (P, 3)
    # soft shadows straight below blocks and the gripper: a cue for their height
    casters = np.concatenate([scene.block_pos, scene.gripper_pos[None]])  # (N + 1, 3)
    radius = np.r_[np.full(scene.n_blocks, HALF * 1.15), 0.035][:, None]  # (N + 1, 1)
    d2 = (fx - casters[:, 0, None]) ** 2 + (fy - casters[:, 1, None]) ** 2  # (N + 1, P)
    dark = 0.55 + 0.45 * np.minimum(casters[:, 2, None] / 0.4, 1.0)  # (N + 1, 1)
    rgb = rgb * np.where(d2 < radius**2, dark, 1.0).min(0)[:, None]  # (P, 3)
    # blocks (world frame) and gripper parts (gripper frame: rotate the rays instead)
    block_t, block_shade = _hit_boxes(
        EYE, cam.dirs, scene.block_pos - HALF, scene.block_pos + HALF
    )  # (N, P) each
    r = rot_z(scene.gripper_yaw)
    g_lo, g_hi, g_rgb = gripper_boxes(scene)
    grip_t, grip_shade = _hit_boxes(
        (EYE - scene.gripper_pos) @ r, r.T @ cam.dirs, g_lo, g_hi
    )  # (G, P) each
    t = np.concatenate([block_t, grip_t])  # (N + G, P)
    shade = np.concatenate([block_shade, grip_shade])  # (N + G, P)
    box_rgb = np.concatenate([PALETTE[scene.block_colour], g_rgb])  # (N + G, 3)
    k = t.argmin(0)  # (P,) nearest box
    cols = np.arange(t.shape[1])
    lit = box_rgb[k] * shade[k, cols][:, None]  # (P, 3)
    rgb = np.where((t[k, cols] < cam.t_floor)[:, None], lit, rgb)  # (P, 3)
    img = (np.clip(rgb, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)  # (P, 3)
    return img.reshape(size, size, 3)


def _sample_box_surfaces(rng, lo, hi, counts):
    """``counts[k]`` points uniform over the top and four sides of each box ``[lo_k, hi_k]``
    (lo, hi (K, 3); counts (K,)): ``(sum counts, 3)``, box by box."""
    box = np.repeat(np.arange(len(counts)), counts)                           # (n,)
    ext = hi - lo                                                             # (K, 3)
    areas = np.c_[ext[:, 0] * ext[:, 1], ext[:, 1] * ext[:, 2], ext[:, 1] * ext[:, 2],
                  ext[:, 0] * ext[:, 2], ext[:, 0] * ext[:, 2]]                # (K, 5) top, -x, +x, -y, +y
    cdf = np.cumsum(areas, 1) / areas.sum(1, keepdims=True)                   # (K, 5)
    face = (rng.random(len(box))[:, None] >= cdf[box, :4]).sum(1)             # (n,) 0..4
    p = lo[box] + rng.random((len(box), 3)) * ext[box]                        # (n, 3)
    p[face == 0, 2] = hi[box[face == 0], 2]
    for f, axis, side in ((1, 0, lo), (2, 0, hi), (3, 1, lo), (4, 1, hi)):
        p[face == f, axis] = side[box[face == f], axis]
    return p


def point_cloud(scene: Scene, n_points: int = 256, seed: int = 0) -> np.ndarray:
    """Coloured points ``(n_points, 6)`` float32: xyz (table units) and rgb in [0, 1].

    The budget is split by fixed weights (table 3, each pad 1, each relay marker 0.5, each
    block 2, gripper 2; the rounding remainder goes to the table), so small objects are always
    represented; table points inside a pad take the pad's colour. A marker's points lie on its
    top face (z = MARKER_Z) in the colour of the pad it names. Block and gripper points lie
    on each box's top and four sides (area-weighted; the gripper's budget is spread over its
    parts at random). Points are then shuffled. Deterministic given ``(scene, n_points, seed)``.
    """
    if not isinstance(scene, Scene):
        raise ValueError(f"point_cloud: scene must be a Scene, got {type(scene).__name__}")
    if isinstance(n_points, bool) or not isinstance(n_points, int | np.integer) or n_points < 16:
        raise ValueError(f"point_cloud: n_points must be an int >= 16, got {n_points!r}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"point_cloud: seed must be a non-negative int, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    M, N = scene.n_pads, scene.n_blocks
    marked = np.flatnonzero(scene.pad_marker >= 0)  # (M',) pads with a marker
    weights = np.r_[np.ones(M), np.full(N, 2.0), 2.0, np.full(len(marked), 0.5)]  # pads, blocks, grip, marks
    counts = np.floor(n_points * weights / (weights.sum() + 3.0)).astype(int)
    n_table = n_points - counts.sum()
    c_pad, c_block, n_grip, c_mark = counts[:M], counts[M:M + N], counts[M + N], counts[M + N + 1:]
    table = np.c_[rng.random((n_table, 2)), np.zeros(n_table)]                 # (n_table, 3)
    inside = (np.abs(table[None, :, :2] - scene.pad_pos[:, None]) <= PAD_SIZE / 2).all(2)  # (M, n_table)
    table_rgb = np.tile(TABLE_RGB, (n_table, 1))                              # (n_table, 3)
    if M:   # a table point inside pads takes the last pad's colour
        last = M - 1 - inside[::-1].argmax(0)                                  # (n_table,)
        table_rgb = np.where(inside.any(0)[:, None], PALETTE[scene.pad_colour][last], table_rgb)
    # pads and markers: flat squares at their pads' centres
    pad_xy = np.repeat(scene.pad_pos, c_pad, 0) + (rng.random((c_pad.sum(), 2)) - 0.5) * PAD_SIZE
    mark_xy = np.repeat(scene.pad_pos[marked], c_mark, 0) \
        + (rng.random((c_mark.sum(), 2)) - 0.5) * MARKER_SIZE
    # blocks (world frame) and gripper parts (gripper frame), sampled together
    g_lo, g_hi, g_rgb = gripper_boxes(scene)
    per_part = np.bincount(rng.choice(len(g_lo), size=n_grip), minlength=len(g_lo))  # (G,)
    surf = _sample_box_surfaces(rng, np.concatenate([scene.block_pos - HALF, g_lo]),
                                np.concatenate([scene.block_pos + HALF, g_hi]), np.r_[c_block, per_part])
    nb = c_block.sum()
    grip = scene.gripper_pos + surf[nb:] @ rot_z(scene.gripper_yaw).T          # (n_grip, 3)
    xyz = np.concatenate([table, np.c_[pad_xy, np.zeros(len(pad_xy))], surf[:nb], grip,
                          np.c_[mark_xy, np.full(len(mark_xy), MARKER_Z)]])
    rgb = np.concatenate([table_rgb, np.repeat(PALETTE[scene.pad_colour], c_pad, 0),
                          np.repeat(PALETTE[scene.block_colour], c_block, 0), np.repeat(g_rgb, per_part, 0),
                          np.repeat(PALETTE[scene.pad_colour[scene.pad_marker[marked]]], c_mark, 0)])
    cloud = np.c_[xyz, rgb].astype(np.float32)                                 # (n, 6)
    return cloud[rng.permutation(n_points)]


def local_cloud(scene: Scene, n_points: int = 256, seed: int = 0, half: float = PAD_SIZE / 2) -> np.ndarray:
    """The gripper's close-up view: the points of :func:`point_cloud` (sampled at four times
    ``n_points``, so the close-up is as densely sampled as a wrist camera would see it) whose xy
    lie within ``half`` of the grasp point's, ``(n, 6)`` float32.

    Over a pad it holds that pad, the marker lying on it and whatever the gripper carries, and
    nothing else: what the scene *there* says, without the rest of the table."""
    cloud = point_cloud(scene, 4 * n_points, seed)
    near = (np.abs(cloud[:, :2] - scene.gripper_pos[:2]) <= half).all(1)
    return cloud[near]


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
