"""Latent interventions (paper App. B.4, Eq. 7): change the generated chain, keep x and K.

    intact    z_1:K
    zeroed    0
    shuffled  [z_pi(1); ...; z_pi(K)]   (pi a permutation != identity when K >= 2)
    cross     z_1:K^(j)                 (the chain of another example j with the same K)

The output is then recomputed from the new chain with fresh hidden states
(:meth:`unildr_lab.UniLaDiR.decode`).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

INTERVENTIONS = ("intact", "zeroed", "shuffled", "cross")


def intervene(latents: list[Tensor], kind: str, seed: int = 0) -> tuple[list[Tensor], int]:
    """Apply intervention ``kind`` to chains (K_b, Q, d). Returns the new chains and the number
    of examples it could not change (K < 2 for shuffled; no other example of the same K for cross)."""
    if kind not in INTERVENTIONS:
        raise ValueError(f"intervention must be one of {INTERVENTIONS}, got {kind!r}")
    rng = np.random.default_rng(seed)
    if kind == "intact":
        return list(latents), 0
    if kind == "zeroed":
        return [torch.zeros_like(z) for z in latents], sum(z.shape[0] == 0 for z in latents)
    if kind == "shuffled":
        out, unchanged = [], 0
        for z in latents:
            K = z.shape[0]
            if K < 2:
                out.append(z)
                unchanged += 1
                continue
            perm = rng.permutation(K)
            while np.all(perm == np.arange(K)):
                perm = rng.permutation(K)
            out.append(z[torch.from_numpy(perm)])
        return out, unchanged
    # cross: rotate the chains within each group of equal K, in a random order
    out = list(latents)
    unchanged = 0
    groups: dict[int, list[int]] = {}
    for b, z in enumerate(latents):
        groups.setdefault(z.shape[0], []).append(b)
    for K, members in groups.items():
        if K == 0 or len(members) < 2:
            unchanged += len(members)
            continue
        order = rng.permutation(members)
        for a, src in zip(order, np.roll(order, 1), strict=True):
            out[int(a)] = latents[int(src)]
    return out, unchanged
