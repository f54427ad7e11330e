"""A live leak check (docs/design.md#what-counts-as-working): does a backbone honour a mask at every layer?

For each position j, perturb the input embedding at j and record which rows' outputs
change. A row i may change only if j is *reachable* from i through the mask (its
transitive closure, :func:`unildr_lab.masks.reachable`); a row that must not see j has to
stay bit-identical. Used by the tests for every backbone and by notebook 02.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .masks import reachable


@dataclass
class LeakReport:
    """changed (L, L): changed[i, j] is True if perturbing j changed row i's output.

    leaks:  (i, j) pairs that changed although i cannot reach j (must be empty);
    blind:  (i, j) pairs with mask[i, j] True (a direct read) that did not change.
    """

    changed: Tensor
    allowed: Tensor
    leaks: list[tuple[int, int]]
    blind: list[tuple[int, int]]

    @property
    def ok(self) -> bool:
        return not self.leaks and not self.blind


@torch.no_grad()
def leak_check(backbone, mask: Tensor, positions: Tensor | None = None, seed: int = 0,
               scale: float = 1.0) -> LeakReport:
    """Run the perturbation test of ``backbone`` under ``mask`` (L, L) with random inputs."""
    L = mask.shape[0]
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(1, L, backbone.hidden_size, generator=g)
    base = backbone(x, mask, positions)[0]                                        # (L, D)
    changed = torch.zeros(L, L, dtype=torch.bool)
    for j in range(L):
        xp = x.clone()
        xp[0, j] += scale * torch.randn(backbone.hidden_size, generator=g)
        out = backbone(xp, mask, positions)[0]
        changed[:, j] = (out != base).any(-1)
    allowed = reachable(mask)
    leaks = [tuple(p) for p in (changed & ~allowed).nonzero().tolist()]
    blind = [tuple(p) for p in (mask & ~changed).nonzero().tolist()]
    return LeakReport(changed, allowed, leaks, blind)
