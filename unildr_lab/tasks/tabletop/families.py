"""Task families of the tabletop: scene sampling, instruction text and success condition.

=============  ===========================================  ======================================
family         instruction                                  success
=============  ===========================================  ======================================
``pick_place``  "put the red block on the blue pad"          block resting on the table inside the
                                                             pad, not held
``stack``       "stack the red block on the green block"     block resting on top of the other
                                                             block (centres within half a side)
``push``        "push the yellow block to the red pad"       block centre inside the pad, on the
                                                             table, and the block never grasped
``sort``        "put every block on the pad of its colour"   every block resting inside the pad of
                                                             its own colour (2-3 blocks, one
                                                             pick-and-place stage per block)
=============  ===========================================  ======================================

"Inside a pad" means the block centre lies within the pad square. Instructions use
only :data:`WORDS` and are split on single spaces, so a word-level vocabulary covers them.
"""

from __future__ import annotations

import numpy as np

from .scene import BLOCK_SIZE, COLOURS, FAMILIES, GRIPPER_RADIUS, HALF, PAD_SIZE, Scene

TEMPLATES = {
    "pick_place": "put the {subject} block on the {target} pad",
    "stack": "stack the {subject} block on the {target} block",
    "push": "push the {subject} block to the {target} pad",
    "sort": "put every block on the pad of its colour",
}
assert tuple(TEMPLATES) == FAMILIES

#: Every word any instruction can contain, in a fixed order.
WORDS: tuple[str, ...] = tuple(
    dict.fromkeys(
        [w for t in TEMPLATES.values() for w in t.split() if not w.startswith("{")]
        + list(COLOURS)
    )
)

PLACE_LOW, PLACE_HIGH = 0.12, 0.88  # object centres are sampled inside this square
PUSH_MARGIN = 0.06  # gap between the fingers and the block before a push starts (room for a
# learned policy to lower its fingers without landing on the block: at 0.03 it often did)
REST_TOL = 1e-3  # a block "rests" at a height when it is within this of it


def instruction(scene: Scene) -> str:
    """The instruction text for the scene's task, e.g. ``"put the red block on the blue pad"``."""
    fam = scene.family
    if fam == "sort":
        return TEMPLATES["sort"]
    subject = COLOURS[scene.block_colour[scene.subject]]
    target_colours = scene.block_colour if fam == "stack" else scene.pad_colour
    return TEMPLATES[fam].format(subject=subject, target=COLOURS[target_colours[scene.target]])


def _rests_in_pad(scene: Scene, block: int, pad: int) -> bool:
    """Block ``block`` lies on the table (not held) with its centre inside pad ``pad``."""
    if block == scene.held:
        return False
    dxy = np.abs(scene.block_pos[block, :2] - scene.pad_pos[pad])  # (2,)
    on_table = abs(scene.block_pos[block, 2] - HALF) < REST_TOL
    return bool(on_table and (dxy <= PAD_SIZE / 2).all())


def success(scene: Scene) -> bool:
    """Whether the scene satisfies its family's success condition (see the module table)."""
    fam = scene.family
    if fam == "pick_place":
        return _rests_in_pad(scene, scene.subject, scene.target)
    if fam == "push":
        return _rests_in_pad(scene, scene.subject, scene.target) and not bool(
            scene.grasped[scene.subject]
        )
    if fam == "stack":
        a, b = scene.subject, scene.target
        if scene.held in (a, b):
            return False
        dxy = np.abs(scene.block_pos[a, :2] - scene.block_pos[b, :2])  # (2,)
        dz = scene.block_pos[a, 2] - scene.block_pos[b, 2]
        return bool((dxy < HALF).all() and abs(dz - BLOCK_SIZE) < REST_TOL)
    if fam == "sort":
        pad_of = {int(c): k for k, c in enumerate(scene.pad_colour)}
        return all(
            int(c) in pad_of and _rests_in_pad(scene, i, pad_of[int(c)])
            for i, c in enumerate(scene.block_colour)
        )
    raise ValueError(f"unknown family {fam!r}; allowed: {FAMILIES}")


def push_path(block_xy: np.ndarray, pad_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where a straight push of a block onto a pad starts and ends (grasp point, xy).

    The fingers (radius GRIPPER_RADIUS) touch the block's side when the grasp point
    is ``s = (HALF + GRIPPER_RADIUS) / max(|d_x|, |d_y|)`` behind its centre along the
    push direction ``d``; the push starts ``PUSH_MARGIN`` further back and ends when
    the block centre reaches the pad centre. Returns ``(start (2,), end (2,))``.
    """
    d = pad_xy - block_xy  # (2,)
    d = d / np.linalg.norm(d)
    s = (HALF + GRIPPER_RADIUS) / np.abs(d).max()
    return block_xy - d * (s + PUSH_MARGIN), pad_xy - d * s


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from point p to segment [a, b] (all (2,))."""
    ab = b - a
    u = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + u * ab)))


def _sample_points(rng, n, existing, min_dist, tries=200):
    """Sample n points (n, 2) in the placement square, each ``min_dist[k]`` from ``existing[k]``.

    ``existing`` is a list of (P_k, 2) arrays. Returns None when rejection sampling gives up.
    """
    out = []
    for _ in range(n):
        for _ in range(tries):
            p = rng.uniform(PLACE_LOW, PLACE_HIGH, size=2)  # (2,)
            groups = [*existing, np.array(out).reshape(-1, 2)]
            if all(
                len(g) == 0 or np.linalg.norm(g - p, axis=1).min() >= d
                for g, d in zip(groups, min_dist, strict=True)
            ):
                out.append(p)
                break
        else:
            return None
    return np.array(out).reshape(-1, 2)


def _push_is_clear(block_pos: np.ndarray, subject: int, pad_xy: np.ndarray) -> bool:
    """The push corridor from behind the subject to the pad is free of other blocks."""
    start, _ = push_path(block_pos[subject, :2], pad_xy)
    if not ((start > 0.02) & (start < 0.98)).all():
        return False
    others = [j for j in range(len(block_pos)) if j != subject]
    return all(
        _segment_distance(block_pos[j, :2], start, pad_xy) >= 2 * BLOCK_SIZE for j in others
    )


def sample_scene(rng: np.random.Generator, family: str) -> Scene:
    """A random initial scene of ``family``: no block starts on a pad or on another block.

    Block colours are distinct, pad colours are distinct. The gripper starts open, high
    above the table (z in [0.2, 0.3]) with a small random yaw.
    """
    if family not in FAMILIES:
        raise ValueError(f"unknown family {family!r}; allowed: {FAMILIES}")
    n_colours = len(COLOURS)
    for _ in range(10_000):  # rejection sampling; a few tries are typical
        if family == "sort":
            n_blocks = int(rng.integers(2, 4))
            block_colour = rng.choice(n_colours, size=n_blocks, replace=False)
            rest = np.setdiff1d(np.arange(n_colours), block_colour)
            distractors = rng.choice(rest, size=int(rng.integers(0, 2)), replace=False)
            pad_colour = rng.permutation(np.concatenate([block_colour, distractors]))
        else:
            n_blocks = int(rng.integers(1 if family == "push" else 2, 4))
            n_pads = int(rng.integers(0, 3) if family == "stack" else rng.integers(2, 4))
            block_colour = rng.choice(n_colours, size=n_blocks, replace=False)
            pad_colour = rng.choice(n_colours, size=n_pads, replace=False)
        pads = _sample_points(rng, len(pad_colour), [], [PAD_SIZE * 1.45])
        if pads is None:
            continue
        blocks = _sample_points(rng, n_blocks, [pads], [0.18, BLOCK_SIZE * 1.75])
        if blocks is None:
            continue
        block_pos = np.concatenate([blocks, np.full((n_blocks, 1), HALF)], axis=1)  # (N, 3)
        subject = int(rng.integers(n_blocks))
        if family == "stack":
            target = int(rng.choice([j for j in range(n_blocks) if j != subject]))
        elif family == "sort":
            subject = target = -1
        else:
            target = int(rng.integers(len(pads)))
        if family == "push" and not _push_is_clear(block_pos, subject, pads[target]):
            continue
        gripper = np.array([*rng.uniform(0.2, 0.8, size=2), rng.uniform(0.2, 0.3)])  # (3,)
        return Scene(
            block_pos=block_pos,
            block_colour=block_colour,
            pad_pos=pads,
            pad_colour=pad_colour,
            gripper_pos=gripper,
            gripper_yaw=float(rng.uniform(-0.5, 0.5)),
            gripper_open=True,
            family=family,
            subject=subject,
            target=target,
        )
    raise RuntimeError(f"sample_scene: could not lay out a {family!r} scene")
