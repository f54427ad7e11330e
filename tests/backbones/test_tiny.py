"""The ``tiny`` backbone: the leak test of docs/design.md#what-counts-as-working, the KV cache, and its
input checks."""

from __future__ import annotations

import random

import pytest
import torch

from unildr_lab import masks as M
from unildr_lab.backbones import BackboneError, TinyConfig, TinyTransformer

D = 32
# Two computation orders of one function (a cached pass / the full pass; GEMMs over 4 rows or
# 5) differ by roundoff, not by a fixed amount: those tests run in float64 (conftest.float64),
# where n * u * sum|terms| over 2 layers is ~1e-12 (test_model.py derives it), rounded up to
# ATOL_F64; a cache or expert that mixes in the wrong rows moves outputs by >= 1e-2. (In float32
# it was 1e-5, one processor's numbers.)
ATOL_F64 = 1e-10


def backbone(n_experts=1, **kw) -> TinyTransformer:
    torch.manual_seed(0)
    cfg = dict(hidden_size=D, num_layers=2, num_heads=4, max_positions=64, n_experts=n_experts)
    return TinyTransformer(TinyConfig(**{**cfg, **kw})).eval()


def random_layout(kind: str, rng: random.Random):
    """One random layout of a pass: (mask (L, L), segments)."""
    n = lambda: rng.randint(1, 3)          # noqa: E731
    Q, K = rng.randint(1, 3), rng.randint(0, 3)
    if kind == "encoding":
        return M.latent_encoding_mask([n() for _ in range(max(K, 1))], Q)
    if kind == "diffusion":
        return M.diffusion_mask(n(), Q, K)
    if kind == "prefix":
        return M.prefix_mask(n(), Q, K, n(), rng.random() < 0.5)
    nt = max(K - 1, 0) if kind == "continuation" else K
    fn = M.continuation_mask if kind == "continuation" else M.reconstruction_mask
    return fn(n(), Q, K, [n() for _ in range(nt)], [rng.random() < 0.5 for _ in range(nt)], n(),
              rng.random() < 0.5)


KINDS = ["encoding", "continuation", "reconstruction", "prefix", "diffusion"]


@pytest.mark.parametrize("n_experts", [1, 2])
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("seed", [0, 1])
def test_leak(kind, n_experts, seed):
    """Perturbing a position a row cannot reach leaves that row bit-identical; perturbing a
    position it reads directly changes it. Two layouts of one pass, padded into one batch."""
    rng = random.Random(1000 * seed + KINDS.index(kind))
    layouts = [random_layout(kind, rng), random_layout(kind, rng)]
    mask, valid = M.pad_masks([m for m, _ in layouts])                         # (2, L, L), (2, L)
    B, L = valid.shape
    pos = torch.zeros(B, L, dtype=torch.long)
    for b, (_, segs) in enumerate(layouts):
        pos[b, : segs[-1].stop] = M.inference_positions(segs)
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, L, D, generator=g)
    experts = torch.randint(0, n_experts, (B, L), generator=g) if n_experts > 1 else None
    net = backbone(n_experts)
    with torch.no_grad():
        base = net(x, mask, pos, experts)
        for b in range(B):
            reach = M.reachable(mask[b])                                        # (L, L)
            for j in range(L):
                x2 = x.clone()
                x2[b, j] += 3.0 * torch.randn(D, generator=g)
                out = net(x2, mask, pos, experts)
                assert torch.equal(out[1 - b], base[1 - b]), "a perturbation crossed examples"
                for i in range(L):
                    same = torch.equal(out[b, i], base[b, i])
                    if not reach[i, j]:
                        assert same, f"{kind}: row {i} changed when unreachable column {j} did"
                    elif mask[b, i, j]:
                        assert not same, f"{kind}: row {i} ignored column {j} it reads"
                    if not valid[b, j] and valid[b, i]:
                        assert same, f"padding column {j} reached real row {i}"


@pytest.mark.parametrize("n_experts", [1, 2])
def test_shared_2d_mask_equals_batched(n_experts):
    mask, _ = M.diffusion_mask(2, 2, 2)
    x = torch.randn(3, mask.shape[0], D)
    net = backbone(n_experts)
    experts = torch.randint(0, n_experts, (mask.shape[0],))
    with torch.no_grad():
        a = net(x, mask, expert_ids=experts)
        b = net(x, mask[None].expand(3, -1, -1), expert_ids=experts[None].expand(3, -1))
    assert torch.equal(a, b)


def test_experts_have_their_own_weights(float64):
    net = backbone(2)
    mask = torch.tril(torch.ones(5, 5, dtype=torch.bool))
    x = torch.randn(1, 5, D)
    with torch.no_grad():
        for p in net.blocks[0].experts[1].parameters():
            p.add_(0.1 * torch.randn_like(p))
        a = net(x, mask, expert_ids=torch.zeros(5, dtype=torch.long))
        b = net(x, mask, expert_ids=torch.tensor([0, 0, 0, 0, 1]))
        c = net(x, mask)                                      # no ids: everything on expert 0
    # shared attention, causal: rows 0..3 unchanged, up to roundoff: expert 0's GEMMs run on 5
    # rows in a and 4 in b, and a BLAS need not give a row the same bits for another row count
    torch.testing.assert_close(a[:, :4], b[:, :4], rtol=0, atol=ATOL_F64)
    assert not torch.allclose(a[:, 4], b[:, 4])
    assert torch.equal(a, c)                                  # the same GEMMs on the same rows


# --- KV cache -----------------------------------------------------------------------------------

def split_layout():
    """A prefix layout whose first ``P`` rows read nothing after ``P`` (segment boundaries)."""
    mask, segs = M.prefix_mask(3, 2, 3, 3, True)               # x (3) | z1 z2 z3 (2 each) | y (3)
    return mask, [s.stop for s in segs]


@pytest.mark.parametrize("n_experts", [1, 2])
@pytest.mark.parametrize("cuts", [[3], [5], [3, 9], [3, 5, 7, 9]])
def test_cache_equals_full_pass(n_experts, cuts, float64):
    mask, _ = split_layout()
    L = mask.shape[0]
    net = backbone(n_experts)
    x = torch.randn(2, L, D)
    experts = torch.randint(0, n_experts, (2, L))
    with torch.no_grad():
        full = net(x, mask, expert_ids=experts)
        cache = net.new_cache()
        parts, lo = [], 0
        for hi in [*cuts, L]:
            parts.append(net(x[:, lo:hi], mask[lo:hi, :hi], expert_ids=experts[:, lo:hi], cache=cache))
            assert cache.length == hi
            lo = hi
    torch.testing.assert_close(torch.cat(parts, dim=1), full, rtol=0, atol=ATOL_F64)


def test_update_cache_false_leaves_the_cache():
    mask, _ = split_layout()
    net = backbone()
    x = torch.randn(1, mask.shape[0], D)
    with torch.no_grad():
        cache = net.new_cache()
        net(x[:, :5], mask[:5, :5], cache=cache)
        before = [(k.clone(), v.clone()) for k, v in cache.layers]
        a = net(x[:, 5:7], mask[5:7, :7], cache=cache, update_cache=False)
        assert cache.length == 5
        for (k0, v0), (k1, v1) in zip(before, cache.layers, strict=True):
            assert torch.equal(k0, k1) and torch.equal(v0, v1)
        b = net(x[:, 5:7], mask[5:7, :7], cache=cache, update_cache=False)
        c = net(x[:, 5:7], mask[5:7, :7], cache=cache)
        assert cache.length == 7
    assert torch.equal(a, b) and torch.equal(a, c)


def test_cache_reorder():
    net = backbone()
    mask = torch.tril(torch.ones(4, 4, dtype=torch.bool))
    x = torch.randn(3, 4, D)
    with torch.no_grad():
        cache = net.new_cache()
        net(x, mask, cache=cache)
        r = cache.reorder(torch.tensor([2, 0]))
        assert r.length == 4 and r.layers[0][0].shape[0] == 2
        assert torch.equal(r.layers[1][1][0], cache.layers[1][1][2])


# --- padding rows ---------------------------------------------------------------------------------

@pytest.mark.parametrize("n_experts", [1, 2])
def test_padding_rows_are_skipped_and_change_nothing(n_experts, float64):
    """``valid`` leaves a packed pass's padding out of every projection: the valid rows' outputs
    and every weight's gradient are those of the full pass up to float64 roundoff (GEMMs over
    fewer rows, ATOL_F64), the padding rows come out zero, and their inputs reach nothing."""
    rng = random.Random(0)
    layouts = [random_layout(kind, rng)[0] for kind in KINDS]                 # five examples
    L = max(len(m) for m in layouts)
    mask = torch.eye(L, dtype=torch.bool).repeat(len(layouts), 1, 1)          # padding reads itself
    valid = torch.zeros(len(layouts), L, dtype=torch.bool)
    for b, m in enumerate(layouts):
        mask[b, :len(m), :len(m)] = m
        valid[b, :len(m)] = True
    assert not valid.all()
    ids = torch.randint(0, n_experts, valid.shape)
    x = torch.randn(len(layouts), L, D)
    out = {}
    for name, v in (("full", None), ("skip", valid)):
        net = backbone(n_experts)
        xx = x.clone().requires_grad_(True)
        h = net(xx, mask, expert_ids=ids, valid=v)
        (h[valid] * torch.linspace(-1, 1, D)).sum().backward()             # padding unread
        out[name] = h.detach(), [p.grad for p in net.parameters()], xx.grad
    (h_full, g_full, x_full), (h_skip, g_skip, x_skip) = out["full"], out["skip"]
    torch.testing.assert_close(h_skip[valid], h_full[valid], rtol=0, atol=ATOL_F64)
    assert torch.equal(h_skip[~valid], torch.zeros_like(h_skip[~valid]))
    for a, b in zip(g_skip, g_full, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=ATOL_F64)
    torch.testing.assert_close(x_skip, x_full, rtol=0, atol=ATOL_F64)
    assert torch.equal(x_skip[~valid], torch.zeros_like(x_skip[~valid]))


def test_bad_valid_mask():
    net = backbone()
    mask = torch.ones(2, 3, 3, dtype=torch.bool)
    with pytest.raises(BackboneError, match="valid must be a \\(2, 3\\) bool mask"):
        net(torch.randn(2, 3, D), mask, valid=torch.ones(2, 3))


# --- bad input ----------------------------------------------------------------------------------

def test_bad_inputs():
    net = backbone()
    x = torch.randn(2, 4, D)
    ok = torch.tril(torch.ones(4, 4, dtype=torch.bool))
    with pytest.raises(BackboneError, match="torch.bool"):
        net(x, ok.float())
    with pytest.raises(BackboneError, match="width 31, the backbone expects 32"):
        net(torch.randn(2, 4, D - 1), ok)
    with pytest.raises(BackboneError, match=r"\(B, L, D\)"):
        net(torch.randn(4, D), ok)
    for bad in (ok[:3], ok[:, :3], torch.ones(3, 4, 4, dtype=torch.bool), torch.ones(4, dtype=torch.bool)):
        with pytest.raises(BackboneError, match="attn_mask must be"):
            net(x, bad)
    with pytest.raises(BackboneError, match="max_positions=64"):
        net(x, ok, position_ids=torch.tensor([0, 1, 2, 64]))
    with pytest.raises(BackboneError, match="max_positions=64"):
        net(torch.randn(1, 65, D), torch.ones(65, 65, dtype=torch.bool))
    with pytest.raises(BackboneError, match="position_ids must be"):
        net(x, ok, position_ids=torch.arange(3))
    with torch.no_grad():
        cache = net.new_cache()
        net(x, ok, cache=cache)
    with pytest.raises(BackboneError, match=r"attn_mask must be \(2, 6\)"):
        net(x[:, :2], ok[:2, :2], cache=cache)          # the mask must cover [past; new]
    with pytest.raises(BackboneError, match="max_positions"):
        big = net.new_cache()
        net(torch.randn(1, 60, D), torch.ones(60, 60, dtype=torch.bool), cache=big)
        net(torch.randn(1, 5, D), torch.ones(5, 65, dtype=torch.bool), cache=big)


@pytest.mark.parametrize("ids", [[0, 1, 2, 0], [0, -1, 1, 0], [0, 1]])
def test_bad_expert_ids(ids):
    net = backbone(2)
    with pytest.raises(BackboneError, match="expert_ids"):
        net(torch.randn(1, 4, D), torch.tril(torch.ones(4, 4, dtype=torch.bool)),
            expert_ids=torch.tensor(ids))


@pytest.mark.parametrize("kw,match", [
    (dict(hidden_size=0), "hidden_size"),
    (dict(hidden_size=32.0), "hidden_size"),
    (dict(num_layers=0), "num_layers"),
    (dict(num_heads=-1), "num_heads"),
    (dict(max_positions=0), "max_positions"),
    (dict(n_experts=0), "n_experts"),
    (dict(n_experts=3), "n_experts must be 1 or 2"),
    (dict(hidden_size=30, num_heads=4), "hidden_size=30"),          # does not split into heads
    (dict(hidden_size=12, num_heads=4), "even width"),               # head width 3: no RoPE pairs
])
def test_config_validation(kw, match):
    with pytest.raises(ValueError, match=match):
        TinyConfig(**kw)
