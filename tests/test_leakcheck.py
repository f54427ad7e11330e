"""The live leak check finds a planted leak and passes an honest backbone."""

import torch

from unildr_lab.backbones import TinyConfig, TinyTransformer
from unildr_lab.leakcheck import leak_check
from unildr_lab.masks import continuation_mask, diffusion_mask, latent_encoding_mask


def _backbone():
    torch.manual_seed(0)
    return TinyTransformer(TinyConfig(hidden_size=16, num_layers=2, num_heads=2)).eval()


def test_honest_masks_pass():
    net = _backbone()
    for mask, _ in (latent_encoding_mask([2, 3], 2),
                    continuation_mask(3, 2, 3, [2, 1], [True, False], 2, True),
                    diffusion_mask(3, 2, 3)):
        rep = leak_check(net, mask)
        assert rep.ok, (rep.leaks[:3], rep.blind[:3])
        assert torch.equal(rep.changed, rep.allowed)       # these layouts are transitively closed


class _Leaky(torch.nn.Module):
    """Wraps a backbone and ignores the mask for one (row, column) pair."""

    def __init__(self, inner, i, j):
        super().__init__()
        self.inner, self.i, self.j = inner, i, j
        self.hidden_size = inner.hidden_size

    def forward(self, x, mask, positions=None):
        m = mask.clone()
        m[self.i, self.j] = True
        return self.inner(x, m, positions)


def test_planted_leak_is_found():
    mask, segs = diffusion_mask(3, 2, 2)
    clean1 = next(s for s in segs if s.kind == "clean" and s.step == 1)
    noisy1 = next(s for s in segs if s.kind == "noisy" and s.step == 1)
    rep = leak_check(_Leaky(_backbone(), clean1.start, noisy1.start), mask)
    assert not rep.ok
    assert (clean1.start, noisy1.start) in rep.leaks
