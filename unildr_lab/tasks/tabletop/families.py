"""Task families of the tabletop: scene sampling, instruction text and success condition.

=============  ===========================================  ======================================
family         instruction                                  success
=============  ===========================================  ======================================
``pick_place``  "put the red block on the blue pad"          block resting on the table inside the
                                                             pad, not held
``stack``       "stack the red block on the green block"     block resting on top of the other
                                                             block (centres within half a side)
``relay``       "put the red block on the pad two hops       block resting inside the pad reached
                from the blue pad"                           by following that many pad markers
``sort``        "put every block on the pad of its colour"   every block resting inside the pad of
                                                             its own colour (2-3 blocks, one
                                                             pick-and-place stage per block)
=============  ===========================================  ======================================

``relay`` is the look-up family, the physical analogue of ``pointer-chase``: every pad carries
a marker, a thin plate in the colour of another pad (along the chain from the start pad each
hop reaches a new pad; every other marker names a random other pad). One hop reads the marker
lying on the current pad and moves to the pad of that colour; the destination is ``hops``
such look-ups away from the start pad, and no single one of them can be read off the scene
before the previous one is done. With 5 pads and up to 3 hops, no shortcut needs fewer
look-ups than the hops (with 4 pads in one cycle, 3 hops forward were 1 back).

"Inside a pad" means the block centre lies within the pad square. Instructions use
only :data:`WORDS` and are split on single spaces, so a word-level vocabulary covers them.
"""

from __future__ import annotations

import numpy as np

from .scene import BLOCK_SIZE, COLOURS, FAMILIES, HALF, PAD_SIZE, Scene

TEMPLATES = {
    "pick_place": "put the {subject} block on the {target} pad",
    "stack": "stack the {subject} block on the {target} block",
    "relay": "put the {subject} block on the pad {hops} {hop} from the {start} pad",
    "sort": "put every block on the pad of its colour",
}
assert tuple(TEMPLATES) == FAMILIES

#: Hop counts as instruction words (``relay``), 1..len(NUMBERS).
NUMBERS = ("one", "two", "three", "four", "five")

#: Every word any instruction can contain, in a fixed order.
WORDS: tuple[str, ...] = tuple(
    dict.fromkeys(
        [w for t in TEMPLATES.values() for w in t.split() if not w.startswith("{")]
        + list(COLOURS) + list(NUMBERS) + ["hop", "hops"]
    )
)

#: Words every template fixes in place, so they tell a policy nothing the other words do not:
#: :func:`content_words` drops them (``hop`` / ``hops`` agree with the hop count).
FUNCTION_WORDS = frozenset({"the", "block", "on", "pad", "from", "hop", "hops", "of", "its"})

PLACE_LOW, PLACE_HIGH = 0.12, 0.88  # object centres are sampled inside this square
REST_TOL = 1e-3  # a block "rests" at a height when it is within this of it


def instruction(scene: Scene) -> str:
    """The instruction text for the scene's task, e.g. ``"put the red block on the blue pad"``."""
    fam = scene.family
    if fam == "sort":
        return TEMPLATES["sort"]
    subject = COLOURS[scene.block_colour[scene.subject]]
    if fam == "relay":
        return TEMPLATES["relay"].format(subject=subject, hops=NUMBERS[scene.hops - 1],
                                         hop="hop" if scene.hops == 1 else "hops",
                                         start=COLOURS[scene.pad_colour[scene.start]])
    target_colours = scene.block_colour if fam == "stack" else scene.pad_colour
    return TEMPLATES[fam].format(subject=subject, target=COLOURS[target_colours[scene.target]])


def roles(text: str) -> tuple[int, int, int]:
    """The colours an instruction gives a role, as indices into COLOURS (-1: none):
    ``(subject block, goal (the destination pad or block), relay start pad)``. Read off the
    instruction text alone (the policy has nothing else), by matching it against the
    templates word by word; a text no template gives (a colour slot that is not a colour, a
    relay hop count that is not one of NUMBERS or disagrees with hop / hops) is refused."""
    words = text.split()
    for template in TEMPLATES.values():
        slots, pattern = {}, template.split()
        if len(pattern) != len(words):
            continue
        for p, w in zip(pattern, words, strict=True):
            if p.startswith("{"):
                slots[p[1:-1]] = w
            elif p != w:
                break
        else:
            if not all(slots[k] in COLOURS for k in ("subject", "target", "start") if k in slots):
                continue
            if "hops" in slots and (slots["hops"] not in NUMBERS
                                    or slots["hop"] != ("hop" if slots["hops"] == NUMBERS[0] else "hops")):
                continue
            colour = {k: COLOURS.index(v) for k, v in slots.items() if k in ("subject", "target", "start")}
            return colour.get("subject", -1), colour.get("target", -1), colour.get("start", -1)
    raise ValueError(f"roles: not a tabletop instruction: {text!r}")


def content_words(text: str) -> str:
    """The instruction without its :data:`FUNCTION_WORDS`, e.g. ``"put red two blue"`` for
    ``"put the red block on the pad two hops from the blue pad"``: the verb and the slots,
    which still name the template (its verb and slot count) and every role. A policy reads
    these (``TabletopTaskConfig.instruction_words``): the function words are most of an
    instruction's tokens and, since x is read in two of the three passes, a large part of a
    training step's tokens (``experiments/step_time.py``). A text that is not a tabletop
    instruction is refused, as by :func:`roles`."""
    roles(text)
    return " ".join(w for w in text.split() if w not in FUNCTION_WORDS)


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
    if fam in ("pick_place", "relay"):
        return _rests_in_pad(scene, scene.subject, scene.target)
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


def relay_path(scene: Scene) -> list[int]:
    """The pads a ``relay`` chain visits: ``[start, hop 1, ..., hop h]`` (pad indices; the last
    is ``scene.target``). Each hop reads the marker lying on the current pad."""
    if scene.family != "relay":
        raise ValueError(f"relay_path: the scene is a {scene.family!r} scene, not 'relay'")
    path = [scene.start]
    for _ in range(scene.hops):
        path.append(int(scene.pad_marker[path[-1]]))
    return path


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


def sample_scene(rng: np.random.Generator, family: str, max_hops: int = 3, relay_pads: int = 5,
                 hop_weights: tuple[float, ...] | None = None) -> Scene:
    """A random initial scene of ``family``: no block starts on a pad or on another block.

    Block colours are distinct, pad colours are distinct. The gripper starts open, high
    above the table (z in [0.2, 0.3]) with a small random yaw. ``relay`` scenes have
    ``relay_pads`` pads, 1-2 blocks and a hop count in ``1..max_hops`` (uniform, or drawn with
    ``hop_weights``, one per hop count; uniform draws the stream it always did); the markers
    along the chain from the start visit ``hops + 1`` distinct pads, every other marker names a
    random other pad (no cycle, so the goal cannot be read off as "the pad whose marker names
    the start", a single look-up backwards).
    """
    if family not in FAMILIES:
        raise ValueError(f"unknown family {family!r}; allowed: {FAMILIES}")
    if not 1 <= max_hops < relay_pads <= len(COLOURS) or max_hops > len(NUMBERS):
        raise ValueError(f"relay needs 1 <= max_hops < relay_pads <= {len(COLOURS)} and max_hops <= "
                         f"{len(NUMBERS)}, got max_hops={max_hops}, relay_pads={relay_pads}")
    n_colours = len(COLOURS)
    for _ in range(10_000):  # rejection sampling; a few tries are typical
        if family == "sort":
            n_blocks = int(rng.integers(2, 4))
            block_colour = rng.choice(n_colours, size=n_blocks, replace=False)
            rest = np.setdiff1d(np.arange(n_colours), block_colour)
            distractors = rng.choice(rest, size=int(rng.integers(0, 2)), replace=False)
            pad_colour = rng.permutation(np.concatenate([block_colour, distractors]))
        elif family == "relay":
            n_blocks = int(rng.integers(1, 3))
            block_colour = rng.choice(n_colours, size=n_blocks, replace=False)
            pad_colour = rng.choice(n_colours, size=relay_pads, replace=False)
        else:
            n_blocks = int(rng.integers(2, 4))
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
        marker, start, hops = None, -1, 0
        if family == "stack":
            target = int(rng.choice([j for j in range(n_blocks) if j != subject]))
        elif family == "sort":
            subject = target = -1
        elif family == "relay":
            if hop_weights is None:
                hops = int(rng.integers(1, max_hops + 1))
            else:
                hops = 1 + int(rng.choice(max_hops, p=np.asarray(hop_weights) / np.sum(hop_weights)))
            path = rng.permutation(relay_pads)[: hops + 1]      # start, hop 1, ..., target
            marker = np.array([int(rng.choice([q for q in range(relay_pads) if q != p]))
                               for p in range(relay_pads)], dtype=np.int64)   # any other pad
            marker[path[:-1]] = path[1:]                         # the chain: a new pad each hop
            start, target = int(path[0]), int(path[-1])
        else:
            target = int(rng.integers(len(pads)))
        gripper = np.array([*rng.uniform(0.2, 0.8, size=2), rng.uniform(0.2, 0.3)])  # (3,)
        return Scene(
            block_pos=block_pos,
            block_colour=block_colour,
            pad_pos=pads,
            pad_colour=pad_colour,
            gripper_pos=gripper,
            gripper_yaw=float(rng.uniform(-0.5, 0.5)),
            gripper_open=True,
            pad_marker=marker,
            family=family,
            subject=subject,
            target=target,
            start=start,
            hops=hops,
        )
    raise RuntimeError(f"sample_scene: could not lay out a {family!r} scene")
