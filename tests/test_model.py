"""``UniLaDiR`` end to end on a tiny configuration: the joint loss, gradients, packing,
generation (cached = uncached), the ablation variants of docs/design.md#variants and bad input
(docs/design.md#what-counts-as-working)."""

from __future__ import annotations

import math

import pytest
import torch

from unildr_lab import UniLaDiR, UniLaDiRConfig, runs
from unildr_lab.backbones import BackboneError
from unildr_lab.chain import ChainError, Example, Piece, Step

BASE = dict(hidden_size=32, num_layers=2, num_heads=4, d_latent=16, vocab_size=24,
            feature_dims={"image": 6, "state": 3}, max_positions=64, max_blocks=4,
            max_answer_tokens=3)
Q, DL = 4, 16


def config(**kw) -> UniLaDiRConfig:
    return UniLaDiRConfig(**{**BASE, **kw})


def model_for(seed=0, **kw) -> UniLaDiR:
    torch.manual_seed(seed)
    return UniLaDiR(config(**kw))


def step(modality: str, g: torch.Generator, n: int) -> Step:
    if modality == "text":
        return Step("text", torch.randint(5, 24, (1 + n % 3,), generator=g))
    return Step(modality, torch.randn(1 + n % 2, BASE["feature_dims"][modality], generator=g))


def example(n: int, K: int, g: torch.Generator, output: str = "text", horizon: int = 3) -> Example:
    """Mixed text / image / state steps; x = question tokens + an image patch + a robot state."""
    mods = ("text", "image", "state")
    steps = [step(mods[(n + i) % 3], g, n + i) for i in range(K)]
    x = [Piece("text", torch.randint(5, 24, (2 + n % 2,), generator=g)),
         Piece("image", torch.randn(2, 6, generator=g)), Piece("state", torch.randn(1, 3, generator=g))]
    y = (Piece("text", torch.randint(5, 24, (1 + n % 2,), generator=g)) if output == "text"
         else Piece("action", torch.randn(horizon, 7, generator=g)))
    return Example(x, steps, y)


def batch(Ks=(0, 1, 2, 3, 4), seed=0, **kw) -> list[Example]:
    g = torch.Generator().manual_seed(seed)
    return [example(n, K, g, **kw) for n, K in enumerate(Ks)]


# Why float64, and where the tolerances come from (the derivation of test_distributed.py, less
# the optimizer). Packed / alone, cached / recomputed and batched / alone run the same function
# with the sums in another order (other row lengths, other matrix shapes, so other kernel
# blocking). Each dot product or softmax sum of length n then differs by |d| <= n * u * sum|terms|;
# for this model (D = 32, at most 64 positions, activations and weights O(1)) n * sum|terms|
# <= 1e3, and 2 layers, 4 blocks of 10 ODE steps and the token loop chain at most ~1e2 such
# evaluations with O(1) gain each: 1e3 * 1e2 * u. In float32 (u = 6e-8) that is above 1e-3:
# a fixed float32 tolerance (1e-5 here before) only said what one processor's kernels did, and
# these tests measured 1e-6 on it, one order below it. In float64 (u = 1.1e-16) it is 1.1e-11;
# ATOL_F64 is that, rounded up (measured: ~1e-15). A real error (a packed row that sees another
# example, a cache that drops or repeats a key) changes outputs by >= 1e-3. Gradients are the
# same sums once more, backwards, and can be near zero: RTOL_F64 on top of ATOL_F64.
# The stop probabilities are the one float32 output (sampler.stop_probs: a float32 softmax of
# the logits): two logits 1e-13 apart can round to adjacent float32 values (|dl| <= eps32 * |l|),
# which moves P by <= P (1 - P) * eps32 * (|l_0| + |l_1|) <= 1e-6 for logits up to 16.
ATOL_F64 = 1e-10
RTOL_F64 = 1e-10
ATOL_STOP = 1e-6


# --- config -------------------------------------------------------------------------------------

def test_defaults_follow_the_paper():
    cfg = UniLaDiRConfig()
    assert (cfg.n_query, cfg.d_latent) == (4, 512)
    assert (cfg.lambda_y, cfg.lambda_diff) == (2.0, 5.0)
    assert (cfg.generator, cfg.ode_steps, cfg.ode_method, cfg.action_steps) == ("flow", 10, "euler", 10)
    assert (cfg.encoding, cfg.latent_target, cfg.schedule) == ("unified", "cont", "joint")
    assert cfg.reasoning


@pytest.mark.parametrize("kw,match", [
    (dict(generator="diffusion"), "generator must be one of"),
    (dict(n_query=0), "n_query must be a positive integer"),
    (dict(lambda_diff=-1.0), "lambda_diff"),
    (dict(feature_dims={"audio": 4}), "unknown continuous modality 'audio'"),
    (dict(latent_target="frozen"), "needs encoding='separate'"),
    (dict(predicted_chain=1.5), "predicted_chain must be in"),
    (dict(diffusion_samples=0), "diffusion_samples must be a positive integer"),
    (dict(diffusion_samples=2, generator="l2"), "diffusion_samples=2 needs the flow generator"),
])
def test_config_validation(kw, match):
    with pytest.raises(ValueError, match=match):
        config(**kw)


# --- the joint loss -----------------------------------------------------------------------------

@pytest.mark.parametrize("lambdas", [{}, dict(lambda_y=0.5, lambda_stop=0.3, lambda_diff=1.7)])
def test_loss_terms(lambdas):
    model = model_for(**lambdas)
    terms = model.loss(batch())
    cfg = model.cfg
    for name in ("cont", "out", "stop", "diff", "total"):
        value = getattr(terms, name)
        assert value.dim() == 0 and math.isfinite(value.item()) and value.item() >= 0, name
    expected = (terms.cont + cfg.lambda_y * terms.out + cfg.lambda_stop * terms.stop
                + cfg.lambda_diff * terms.diff)
    torch.testing.assert_close(terms.total, expected)
    assert all(getattr(terms, k).item() > 0 for k in ("cont", "out", "stop", "diff"))
    terms.total.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_gradients_reach_the_encoder_from_continuation_not_from_diffusion():
    model = model_for()
    data = batch((2, 3, 1))
    q = model.encoder.paths["unified"].query                       # (Q, D)
    z = model.encode(data)
    xs = model._x_embeds(data)
    cont, out, _ = model._continuation(data, z, xs)
    (g_cont,) = torch.autograd.grad(cont, q, retain_graph=True)
    (g_out,) = torch.autograd.grad(out, q, retain_graph=True)
    assert float(g_cont.abs().sum()) > 0 and float(g_out.abs().sum()) > 0
    diff = model._diffusion(data, z, xs)
    (g_diff,) = torch.autograd.grad(diff, q, allow_unused=True, retain_graph=True)
    assert g_diff is None or float(g_diff.abs().sum()) == 0      # sg(z*): diffusion never reaches q
    (g_zs,) = torch.autograd.grad(diff, z[0], allow_unused=True, retain_graph=True)
    assert g_zs is None or float(g_zs.abs().sum()) == 0
    w = model.backbone.blocks[0].experts[0].qkv.weight            # ... but it trains the backbone
    (g_w,) = torch.autograd.grad(diff, w)
    assert float(g_w.abs().sum()) > 0


def test_latent_noise_perturbs_only_what_the_continuation_pass_reads_in_training():
    data = batch((2, 3, 1))
    plain, noisy = model_for(), model_for(latent_noise=0.5)
    torch.manual_seed(7)
    a = plain.loss(data)
    torch.manual_seed(7)
    b = noisy.loss(data)
    assert a.cont.item() != b.cont.item() and a.out.item() != b.out.item()     # pass 2 reads z* + noise
    z = plain.encode(data)
    xs = plain._x_embeds(data)
    torch.manual_seed(3)
    d_plain = plain._diffusion(data, z, xs)
    torch.manual_seed(3)
    d_noisy = noisy._diffusion(data, noisy.encode(data), noisy._x_embeds(data))
    torch.testing.assert_close(d_plain, d_noisy, rtol=0, atol=0)                # pass 3 reads sg(z*)
    plain.eval(), noisy.eval()
    torch.manual_seed(7)
    a = plain.loss(data)
    torch.manual_seed(7)
    b = noisy.loss(data)
    torch.testing.assert_close(a.total, b.total, rtol=0, atol=0)                # never outside training


def test_diffusion_samples_are_copy_major_draws_with_one_estimate_per_block():
    """M draws of every block, copy-major (row m * N + n is a draw of block n, each with its own
    t and eps), and one clean estimate per block. That the loss averages every draw, each seeing
    what a single noisy block sees, is checked against the loop reference (test_reference.py)."""
    data = batch((2, 3, 1, 2))
    model = model_for(diffusion_samples=3, flow_prediction="clean")
    z, xs = model.encode(data), model._x_embeds(data)
    loss, z_hat = model._diffusion(data, z, xs, estimates=True)
    assert [h.shape for h in z_hat] == [b.shape for b in z] and bool(torch.isfinite(loss))
    z_all = torch.cat(z).detach()
    nb = model.generator.training_inputs(z_all, 3)
    left = (1 - nb.t).reshape(-1, 1, 1)
    # z* of block n, elementwise in float32 (no sums): <= 6 u (|eps| + |z|) ~ 3e-6, within the default
    torch.testing.assert_close(nb.z_in + left * nb.target, z_all.repeat(3, 1, 1))
    N = z_all.shape[0]
    assert len(set(nb.t.tolist())) == 3 * N                                        # fresh t per draw


@pytest.mark.parametrize("gen,pred", [("flow", "velocity"), ("flow", "clean"), ("l2", "velocity")])
def test_predicted_chain_feeds_the_generators_own_estimates_to_the_continuation_pass(gen, pred):
    data = batch((2, 3, 1, 2))
    kw = dict(generator=gen, flow_prediction=pred)

    def grads(p: float):
        model = model_for(predicted_chain=p, **kw)
        torch.manual_seed(7)
        model.loss(data).total.backward()
        return model, model.encoder.paths["unified"].out.weight.grad

    _, g0 = grads(0.0)
    model, g1 = grads(1.0)
    assert g0 is not None and g0.abs().sum() > 0              # z* reaches L_cont through pass 2 ...
    assert g1 is None or g1.abs().sum() == 0                  # ... not when pass 2 reads sg(z_hat)
    z, xs = model.encode(data), model._x_embeds(data)
    torch.manual_seed(3)
    loss, z_hat = model._diffusion(data, z, xs, estimates=True)
    assert [h.shape for h in z_hat] == [b.shape for b in z] and not any(h.requires_grad for h in z_hat)
    torch.manual_seed(3)
    torch.testing.assert_close(loss, model._diffusion(data, z, xs), rtol=0, atol=0)
    if gen == "flow":      # the estimate is the clean block the head implies at (z_t, t)
        torch.manual_seed(3)
        nb = model.generator.training_inputs(torch.cat(z))
        est = model.generator.estimate(torch.cat(z_hat).new_zeros(nb.z_in.shape), nb)
        want = nb.z_in if pred == "velocity" else torch.zeros_like(nb.z_in)   # v_hat = 0 / z_hat = 0
        torch.testing.assert_close(est, want)
    model.eval()                                              # never outside training
    torch.manual_seed(7)
    a = model.loss(data)
    plain = model_for(**kw).eval()
    plain.load_state_dict(model.state_dict())
    torch.manual_seed(7)
    torch.testing.assert_close(a.total, plain.loss(data).total, rtol=0, atol=0)


def test_encoding_is_independent_of_packing(float64):
    model = model_for().eval()
    data = batch((3, 0, 2, 4, 1), seed=3)
    with torch.no_grad():
        together = model.encode(data)
        for ex, zb in zip(data, together, strict=True):
            alone = model.encode([ex])[0]
            assert alone.shape == zb.shape == (ex.n_steps, Q, DL)
            torch.testing.assert_close(zb, alone, rtol=0, atol=ATOL_F64)


@pytest.mark.parametrize("output", ["text", "action"])
def test_sharing_rows_changes_no_loss_term(monkeypatch, output, float64):
    """Training packs short examples into shared rows (block-diagonal masks, packing.Canvas);
    every loss term and gradient equals that of one example per row."""
    import unildr_lab.encoder
    import unildr_lab.model
    from unildr_lab.packing import Canvas

    kw = dict(output="action", mot=True, action_horizon=3) if output == "action" else {}
    data = batch((0, 1, 2, 3, 4, 1, 0), seed=5, **({"output": "action"} if kw else {}))

    def run(pack: bool):
        class Rows(Canvas):
            def __init__(self, *a, **k):
                super().__init__(*a, **k, pack=pack)
                seen.append((self.B, self.R))
        for mod in (unildr_lab.model, unildr_lab.encoder):
            monkeypatch.setattr(mod, "Canvas", Rows)
        model = model_for(seed=2, **kw)
        torch.manual_seed(9)
        terms = model.loss(data)
        terms.total.backward()
        return terms, {n: p.grad for n, p in model.named_parameters() if p.grad is not None}

    seen: list[int] = []
    (packed, g_packed), rows_packed = run(True), list(seen)
    seen.clear()
    (alone, g_alone), rows_alone = run(False), list(seen)
    assert all(r == b for b, r in rows_alone)
    assert sum(r for _, r in rows_packed) < sum(b for b, _ in rows_alone)
    for key in ("cont", "out", "stop", "diff", "total"):
        torch.testing.assert_close(getattr(packed, key), getattr(alone, key), rtol=RTOL_F64, atol=0)
    assert g_packed.keys() == g_alone.keys()
    for n in g_alone:
        torch.testing.assert_close(g_packed[n], g_alone[n], rtol=RTOL_F64, atol=ATOL_F64, msg=n)


@pytest.mark.parametrize("kw", [
    {},                                                           # text answers
    dict(output="action", mot=True, action_horizon=3, diffusion_samples=2),   # MoT, two draws
    dict(encoding="separate", latent_target="recon"),
    dict(target_refresh=5),                                       # pass 3 reads the snapshot
])
def test_passes_two_and_three_in_one_call_equal_one_call_each(kw, float64):
    """The trainer runs passes 2 and 3 in one backbone call that holds x once
    (``_continuation_and_diffusion``); every loss term and gradient equals that of one call per
    pass with the same draws (float64: ATOL_F64 / RTOL_F64), and one call is made, not two."""
    out = {"output": "action", "horizon": 3} if kw.get("output") == "action" else {}
    data = batch((0, 1, 2, 3, 4, 1), seed=4, **out)

    def run(one_call: bool):
        model = model_for(seed=3, **kw)
        if kw.get("target_refresh"):
            model.fix_encoder()
        calls = []
        backbone_forward = model.backbone.forward
        model.backbone.forward = lambda *a, **k: calls.append(1) or backbone_forward(*a, **k)
        if not one_call:
            model._continuation_and_diffusion = lambda ex, z, targets, xs: (
                *model._continuation(ex, z, xs), model._diffusion(ex, targets, xs))
        torch.manual_seed(9)
        terms = model.loss(data)
        terms.total.backward()
        return terms, {n: p.grad for n, p in model.named_parameters() if p.grad is not None}, len(calls)

    (one, g_one, n_one), (two, g_two, n_two) = run(True), run(False)
    assert n_two == n_one + 1
    assert float(one.diff.detach()) > 0 and float(one.cont.detach()) > 0
    for key in ("cont", "out", "stop", "diff", "total"):
        torch.testing.assert_close(getattr(one, key), getattr(two, key), rtol=RTOL_F64, atol=0, msg=key)
    assert g_one.keys() == g_two.keys()
    for n in g_two:
        torch.testing.assert_close(g_one[n], g_two[n], rtol=RTOL_F64, atol=ATOL_F64, msg=n)


def test_first_fit_packs_longest_first_without_overflow():
    from unildr_lab.packing import first_fit

    row, offset = first_fit([5, 2, 3, 1, 4], capacity=5)
    assert (row, offset) == ([0, 2, 2, 1, 1], [0, 3, 0, 4, 0])     # 5 | 4 1 | 3 2
    for r in set(row):
        items = sorted((offset[b], offset[b] + n) for b, n in enumerate([5, 2, 3, 1, 4]) if row[b] == r)
        assert items[-1][1] <= 5 and all(a[1] <= b[0] for a, b in zip(items, items[1:], strict=False))
    with pytest.raises(ValueError, match="does not fit a row of 4"):
        first_fit([5, 2], capacity=4)


def test_decode_is_independent_of_batching():
    model = model_for().eval()
    data = batch((3, 0, 2), seed=4)
    chains = [torch.randn(ex.n_steps, Q, DL) for ex in data]
    together = model.decode(data, chains)
    for b, ex in enumerate(data):
        alone = model.decode([ex], [chains[b]])
        assert torch.equal(alone.answers[0], together.answers[b])


# --- overfitting a fixed data set ---------------------------------------------------------------

def overfit_data() -> list[Example]:
    """8 examples, K = 1..3; x names the example and K, the answer is a function of the steps.

    600 one-cycle AdamW steps learn it from every model seed tried (0-5), ~10 s on one core."""
    g = torch.Generator().manual_seed(1)
    data = []
    for n in range(8):
        K = 1 + n % 3
        steps = []
        for i in range(K):
            m = ("text", "image", "state")[(n + i) % 3]
            steps.append(Step("text", torch.tensor([10 + i, 14 + n % 4])) if m == "text"
                         else Step(m, torch.randn(2 if m == "image" else 1, 6 if m == "image" else 3,
                                                  generator=g)))
        x = [Piece("text", torch.tensor([18 + n % 6, 5 + K])), Piece("image", torch.randn(1, 6, generator=g))]
        data.append(Example(x, steps, Piece("text", torch.tensor([5 + (3 * n + K) % 19]))))
    return data


@pytest.fixture(scope="module")
def trained(one_thread):
    torch.manual_seed(0)
    model = UniLaDiR(config())
    data = overfit_data()
    steps = 600
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=1e-2, total_steps=steps, pct_start=0.1)
    first = None
    for _ in range(steps):
        terms = model.loss(data)
        opt.zero_grad()
        terms.total.backward()
        opt.step()
        sched.step()
        first = first if first is not None else terms.total.item()
    model.eval()
    with torch.no_grad():
        last = model.loss(data).total.item()
    return model, data, first, last


def test_overfit(trained):
    """A float32 training, so its numbers differ across processors; what is asserted has margins
    that a roundoff-sized change cannot cross: model seeds 0-5 (each an O(1) change of every
    weight) give first / last = 20-71 against the 5 asserted, every stop probability within
    0.003 of 0 or 1 and every answer right."""
    model, data, first, last = trained
    assert last < first / 5
    gen = model.generate(data, generator=torch.Generator().manual_seed(0))
    assert gen.n_blocks.tolist() == [ex.n_steps for ex in data]     # the stop prediction is learned
    for ex, p in zip(data, gen.stop_probs, strict=True):
        assert p.shape == (ex.n_steps + 1,)
    assert [a.tolist() for a in gen.answers] == [ex.output.data.tolist() for ex in data]


# --- generation ---------------------------------------------------------------------------------

def assert_same_generation(a, b):
    assert torch.equal(a.n_blocks, b.n_blocks)
    for za, zb in zip(a.latents, b.latents, strict=True):
        torch.testing.assert_close(za, zb, rtol=0, atol=ATOL_F64)
    for pa, pb in zip(a.stop_probs, b.stop_probs, strict=True):
        torch.testing.assert_close(pa, pb, rtol=0, atol=ATOL_STOP)
    if a.answers is not None:
        assert [x.tolist() for x in a.answers] == [x.tolist() for x in b.answers]
    if a.actions is not None:
        torch.testing.assert_close(a.actions, b.actions, rtol=0, atol=ATOL_F64)


def test_cached_equals_uncached_free_stopping(trained, as_float64):
    model, data = as_float64(*trained[:2])
    kw = dict(method="midpoint")
    a = model.generate(data, generator=torch.Generator().manual_seed(5), **kw)
    b = model.generate(data, generator=torch.Generator().manual_seed(5), use_cache=False, **kw)
    assert_same_generation(a, b)
    assert a.n_blocks.tolist() == [ex.n_steps for ex in data]


@pytest.mark.parametrize("method", ["euler", "heun"])
def test_cached_equals_uncached_forced(method, float64):
    model = model_for().eval()
    data = batch((0, 1, 2, 3))
    force = [2, 0, 3, 1]
    a = model.generate(data, generator=torch.Generator().manual_seed(2), force_blocks=force, method=method)
    b = model.generate(data, generator=torch.Generator().manual_seed(2), force_blocks=force, method=method,
                       use_cache=False)
    assert a.n_blocks.tolist() == force
    assert_same_generation(a, b)
    assert [p.shape[0] for p in a.stop_probs] == [k + 1 for k in force]


def test_same_seed_same_generation_other_seed_other_latents():
    model = model_for().eval()
    data = batch((0, 1))
    a = model.generate(data, generator=torch.Generator().manual_seed(9), force_blocks=[2, 2])
    b = model.generate(data, generator=torch.Generator().manual_seed(9), force_blocks=[2, 2])
    c = model.generate(data, generator=torch.Generator().manual_seed(10), force_blocks=[2, 2])
    assert all(torch.equal(x, y) for x, y in zip(a.latents, b.latents, strict=True))
    assert not torch.allclose(a.latents[0], c.latents[0])


def test_latent_temperature_scales_the_starting_noise_of_the_thought_blocks():
    """T = 0 starts every block's ODE at 0: the chain no longer depends on the noise draws;
    T = 1 is the default sampler exactly; a negative T is refused."""
    import dataclasses
    model = model_for().eval()
    data = batch((0, 1))
    ref = model.generate(data, generator=torch.Generator().manual_seed(9), force_blocks=[2, 2])
    model.cfg = dataclasses.replace(model.cfg, latent_temperature=1.0)
    same = model.generate(data, generator=torch.Generator().manual_seed(9), force_blocks=[2, 2])
    assert all(torch.equal(x, y) for x, y in zip(ref.latents, same.latents, strict=True))
    model.cfg = dataclasses.replace(model.cfg, latent_temperature=0.0)
    a = model.generate(data, generator=torch.Generator().manual_seed(9), force_blocks=[2, 2])
    b = model.generate(data, generator=torch.Generator().manual_seed(10), force_blocks=[2, 2])
    assert all(torch.equal(x, y) for x, y in zip(a.latents, b.latents, strict=True))
    assert not torch.allclose(a.latents[0], ref.latents[0])
    with pytest.raises(ValueError, match="latent_temperature"):
        dataclasses.replace(model.cfg, latent_temperature=-0.5)


def test_action_temperature_scales_the_starting_noise_of_the_action_chunk(monkeypatch):
    """The action head's ODE starts from T * noise: T = 0 makes the chunk a function of the
    prefix alone (any generator, the same chunk); T = 1 is the sampler as it was, bit for bit
    (a config without the field; the ODE starts from the plain draw); a negative T is refused."""
    import dataclasses

    from unildr_lab.sampler import decode_output, generate_chain
    H = 3
    kw = dict(output="action", mot=True, action_horizon=H)
    old = model_for(**kw).eval()                                  # the field not set
    assert "action_temperature" not in BASE and old.cfg.action_temperature == 1.0
    data = batch((0, 2), output="action", horizon=H)
    starts = []

    def decoder(model):
        g = torch.Generator().manual_seed(9)
        _, prefix = generate_chain(model, data, generator=g, force_blocks=[1, 2])
        sample = model.action_flow.sample
        monkeypatch.setattr(model.action_flow, "sample",
                            lambda predict, noise, *a: starts.append(noise) or sample(predict, noise, *a))

        def chunk(seed: int) -> torch.Tensor:
            with torch.no_grad():
                return decode_output(model, prefix, data, torch.Generator().manual_seed(seed))[1]
        return chunk

    ref = decoder(old)(3)                                          # (B, H, 7)
    draw = torch.randn(2, H, 7, generator=torch.Generator().manual_seed(3))
    assert torch.equal(starts[-1], draw)                           # the old start: the plain draw
    model = model_for(**kw, action_temperature=1.0).eval()
    chunk = decoder(model)
    assert torch.equal(chunk(3), ref) and torch.equal(starts[-1], draw)
    assert not torch.allclose(chunk(4), ref)                       # T = 1: the chunk follows the draw
    model.cfg = dataclasses.replace(model.cfg, action_temperature=0.0)
    a, b = chunk(3), chunk(4)
    assert not starts[-1].any() and torch.equal(a, b)              # T = 0: no noise left
    assert not torch.allclose(a, ref)
    model.cfg = dataclasses.replace(model.cfg, action_temperature=0.5)
    chunk(3)
    assert torch.equal(starts[-1], 0.5 * draw)
    with pytest.raises(ValueError, match="action_temperature"):
        dataclasses.replace(model.cfg, action_temperature=-0.5)
    with pytest.raises(ValueError, match="action_temperature"):
        config(action_temperature=-1e-3)


def test_a_batch_generates_as_if_alone(float64):
    """Examples that stop early keep running masked out: the l2 generator is deterministic, so
    every example's chain and answer in a batch equal its own, alone."""
    model = model_for(generator="l2").eval()
    data = batch((0, 1, 3, 2), seed=6)
    force = [0, 3, 1, 2]
    together = model.generate(data, force_blocks=force)
    for b, ex in enumerate(data):
        alone = model.generate([ex], force_blocks=[force[b]])
        torch.testing.assert_close(together.latents[b], alone.latents[0], rtol=0, atol=ATOL_F64)
        torch.testing.assert_close(together.stop_probs[b], alone.stop_probs[0], rtol=0, atol=ATOL_STOP)
        assert torch.equal(together.answers[b], alone.answers[0])


def test_trajectories(trained, as_float64):
    model, data = as_float64(*trained[:2])
    kw = dict(generator=torch.Generator().manual_seed(1), steps=4)
    gen = model.generate(data, return_trajectory=True, **kw)
    plain = model.generate(data, generator=torch.Generator().manual_seed(1), steps=4)
    for b in range(len(data)):
        K = int(gen.n_blocks[b])
        assert gen.trajectories[b].shape == (K, 5, Q, DL)
        assert torch.equal(gen.trajectories[b][:, -1], gen.latents[b])
        torch.testing.assert_close(gen.latents[b], plain.latents[b], rtol=0, atol=ATOL_F64)
    first = torch.Generator().manual_seed(1)
    noise = torch.randn(len(data), Q, DL, generator=first, dtype=torch.float64)  # block 1, t = 0
    for b in range(len(data)):
        assert torch.equal(gen.trajectories[b][0, 0], noise[b])


def test_decode_reproduces_generation(trained):
    model, data, _, _ = trained
    gen = model.generate(data, generator=torch.Generator().manual_seed(3))
    dec = model.decode(data, gen.latents)
    assert [a.tolist() for a in dec.answers] == [a.tolist() for a in gen.answers]
    assert torch.equal(dec.n_blocks, gen.n_blocks)
    uncached = model.decode(data, gen.latents, use_cache=False)
    assert [a.tolist() for a in uncached.answers] == [a.tolist() for a in gen.answers]


# --- variants (docs/design.md#variants) ---------------------------------------------------------

VARIANTS = {
    "separate": (dict(encoding="separate"), {"text", "image", "state"}),
    "unified-text-image": (dict(unified_modalities=("text", "image")), {"unified", "state"}),
    "unified-image": (dict(unified_modalities=("image",)), {"unified", "text", "state"}),
    "recon": (dict(latent_target="recon"), {"unified"}),
    "frozen": (dict(latent_target="frozen", encoding="separate"), {"text", "image", "state"}),
    "l2": (dict(generator="l2"), {"unified"}),
    "cosine": (dict(generator="cosine"), {"unified"}),
    "separate-stage": (dict(schedule="separate-stage"), {"unified"}),
    "heun-5": (dict(ode_method="heun", ode_steps=5), {"unified"}),
}


@pytest.mark.parametrize("name", VARIANTS)
def test_variant_runs(name, float64):
    kw, paths = VARIANTS[name]
    model = model_for(**kw)
    assert set(model.encoder.paths) == paths
    data = batch((0, 1, 3, 2))
    terms = model.loss(data)
    assert all(math.isfinite(v) for v in terms.floats().values())
    terms.total.backward()
    assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in model.parameters())
    model.eval()
    gen = model.generate(data, generator=torch.Generator().manual_seed(0))
    assert len(gen.latents) == len(data) and len(gen.answers) == len(data)
    for b, z in enumerate(gen.latents):
        assert z.shape == (int(gen.n_blocks[b]), Q, DL)
        assert int(gen.n_blocks[b]) <= model.cfg.max_blocks
    forced = model.generate(data, generator=torch.Generator().manual_seed(0), force_blocks=[1, 2, 0, 1])
    uncached = model.generate(data, generator=torch.Generator().manual_seed(0), force_blocks=[1, 2, 0, 1],
                              use_cache=False)
    assert_same_generation(forced, uncached)


def test_recon_targets_every_step():
    """recon supervises every step (also step 1): cont > 0 even when every K is 1."""
    data = batch((1, 1))
    assert model_for(latent_target="recon").loss(data).cont.item() > 0
    assert model_for(latent_target="cont").loss(data).cont.item() == 0


def test_frozen_encoder_has_no_trainable_parameters():
    model = model_for(latent_target="frozen", encoding="separate")
    assert all(not p.requires_grad for p in model.encoder.parameters())
    model.loss(batch((2, 3))).total.backward()
    assert all(p.grad is None for p in model.encoder.parameters())
    assert any(p.grad is not None for p in model.backbone.parameters())


def perturb(module: torch.nn.Module, scale=0.05):
    with torch.no_grad():
        for p in module.parameters():
            p.add_(scale * torch.randn_like(p))


def test_separate_stage_fix_encoder(float64):
    model = model_for(schedule="separate-stage")
    data = batch((1, 2, 3))
    stage1 = model.loss(data, diffusion=False)
    assert stage1.diff.item() == 0
    stage1.total.backward()
    with torch.no_grad():
        z0 = model.encode(data)
        perturb(model.backbone)
        z1 = model.encode(data)
    assert not torch.allclose(z0[2], z1[2])                         # before: the live encoder
    model.fix_encoder()
    with torch.no_grad():
        z2 = model.encode(data)
        perturb(model.backbone)
        perturb(model.embed.features)
        perturb(model.encoder)
        z3 = model.encode(data)
    for a, b, c in zip(z1, z2, z3, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=ATOL_F64)      # the snapshot is the current state
        assert torch.equal(b, c)                                     # ... and stays fixed
    model.zero_grad()
    model.loss(data).total.backward()
    assert model.encoder.paths["unified"].query.grad is None


def test_target_refresh_gives_the_generator_a_snapshot_and_the_continuation_the_live_encoder(float64):
    """``target_refresh``: the diffusion pass learns the snapshot's blocks (refreshed by
    ``fix_encoder``), the continuation pass reads and trains the live encoder; before the first
    snapshot, and with ``target_refresh=0``, both are z*."""
    model = model_for(target_refresh=2)
    data = batch((1, 2, 3))
    with torch.no_grad():
        live = model.encode(data)
        assert model.diffusion_targets(data, live) is live              # no snapshot yet
        model.fix_encoder()
        perturb(model.backbone)
        perturb(model.encoder)
        moved, target = model.encode(data), model.diffusion_targets(data, model.encode(data))
    for a, b, c in zip(live, moved, target, strict=True):
        torch.testing.assert_close(a, c, rtol=0, atol=ATOL_F64)       # the snapshot's, not the live one's
        assert not torch.allclose(b, c)
    model.zero_grad()
    model.loss(data).total.backward()
    assert model.encoder.paths["unified"].query.grad is not None        # the live encoder still trains
    assert all(p.grad is None for p in model.fixed_encoder.parameters())
    plain = model_for()
    z = plain.encode(data)
    assert plain.diffusion_targets(data, z) is z
    refresh = runs.stage_switch(10)
    refreshed = []
    model.fix_encoder = lambda: refreshed.append(True)
    for s in range(7):
        refresh(model, s)
    assert len(refreshed) == 4                                          # steps 0, 2, 4, 6
    with pytest.raises(ValueError, match="target_refresh"):
        config(target_refresh=2, schedule="separate-stage")
    with pytest.raises(ValueError, match="target_refresh"):
        config(target_refresh=-1)
    with pytest.raises(ValueError, match="target_refresh"):
        config(target_refresh=2, reasoning=False)


def test_fix_encoder_needs_separate_stage():
    with pytest.raises(ValueError, match="separate-stage"):
        model_for().fix_encoder()


def test_direct_baseline_has_no_chain():
    model = model_for(reasoning=False)
    assert model.encoder is None
    data = batch((0, 2, 3))
    terms = model.loss(data)
    assert terms.diff.item() == 0 and terms.stop.item() == 0 and math.isfinite(terms.total.item())
    terms.total.backward()
    gen = model.eval().generate(data)
    assert gen.n_blocks.tolist() == [0, 0, 0]
    assert all(z.shape == (0, Q, DL) for z in gen.latents)


def test_action_output_with_mot(float64):
    H = 3
    model = model_for(output="action", mot=True, action_horizon=H)
    assert model.backbone.n_experts == 2
    data = batch((0, 1, 3), output="action", horizon=H)
    terms = model.loss(data)
    assert all(math.isfinite(v) for v in terms.floats().values())
    terms.total.backward()
    expert1 = model.backbone.blocks[0].experts[1].qkv.weight
    assert expert1.grad is not None and float(expert1.grad.abs().sum()) > 0   # the action expert learns
    model.eval()
    gen = model.generate(data, generator=torch.Generator().manual_seed(0))
    assert gen.answers is None and gen.actions.shape == (3, H, 7)
    assert torch.isfinite(gen.actions).all()
    kw = dict(force_blocks=[1, 0, 2])
    a = model.generate(data, generator=torch.Generator().manual_seed(4), **kw)
    b = model.generate(data, generator=torch.Generator().manual_seed(4), use_cache=False, **kw)
    assert_same_generation(a, b)


def test_regression_trajectories_have_one_shape():
    model = model_for(generator="l2").eval()
    gen = model.generate(batch((0, 1)), force_blocks=[0, 2], return_trajectory=True, steps=6)
    assert gen.trajectories[0].shape[1:] == gen.trajectories[1].shape[1:]


# --- bad input (docs/design.md#what-counts-as-working) ------------------------------------------

def replace_input(ex: Example, j: int, piece: Piece) -> Example:
    inputs = list(ex.inputs)
    inputs[j] = piece
    return Example(inputs, ex.steps, ex.output)


def with_steps(ex: Example, steps) -> Example:
    return Example(ex.inputs, list(steps), ex.output)


def nan_at(t: torch.Tensor, value=float("nan")) -> torch.Tensor:
    t = t.clone()
    t.view(-1)[0] = value
    return t


def bad_cases():
    ex = batch((2,))[0]
    img = ex.inputs[1].data
    return {
        "width": (replace_input(ex, 1, Piece("image", torch.randn(2, 5))), ChainError,
                  "image features have width 5, the model expects 6"),
        "step-width": (with_steps(ex, [Step("state", torch.randn(1, 4))]), ChainError,
                       "step 1 features: state features have width 4"),
        "unknown-input": (replace_input(ex, 0, Piece("audio", torch.randn(2, 6))), ChainError,
                          "unknown modality 'audio'"),
        "unknown-step": (with_steps(ex, [Step("smell", torch.randn(1, 3))]), ChainError,
                         "step 1: unknown modality 'smell'"),
        "unconfigured": (with_steps(ex, [Step("pointcloud", torch.randn(3, 3))]), ChainError,
                         "no feature width for modality 'pointcloud'"),
        "nan-input": (replace_input(ex, 1, Piece("image", nan_at(img))), ChainError, "NaN or inf"),
        "inf-input": (replace_input(ex, 1, Piece("image", nan_at(img, float("inf")))), ChainError,
                      "NaN or inf"),
        "nan-step": (with_steps(ex, [Step("state", nan_at(torch.randn(1, 3)))]), ChainError,
                     "step 1 features: state features contain NaN or inf"),
        "inf-target": (with_steps(ex, [Step("image", torch.randn(2, 6),
                                            nan_at(torch.randn(2, 6), -float("inf")))]),
                       ChainError, "step 1 target: image features contain NaN or inf"),
        "too-long-chain": (with_steps(ex, [Step("text", torch.tensor([5, 6]))] * 5), ChainError,
                           "chain has 5 steps, more than max_blocks=4"),
        "token-range": (replace_input(ex, 0, Piece("text", torch.tensor([5, 24]))), ChainError,
                        "token id out of range"),
        "empty-step": (with_steps(ex, [Step("text", torch.zeros(0, dtype=torch.long))]), ChainError,
                       "empty text segment"),
        "wrong-output": (Example(ex.inputs, ex.steps, Piece("action", torch.randn(3, 7))), ValueError,
                         "output is action, the model predicts text"),
        "too-long-sequence": (replace_input(ex, 0, Piece("text", torch.full((70,), 5))), BackboneError,
                              "max_positions=64"),
    }


BAD = bad_cases()


@pytest.mark.parametrize("name", BAD)
def test_bad_input_in_training(name):
    ex, exc, match = BAD[name]
    good = batch((1,), seed=5)[0]
    with pytest.raises(exc, match=match):
        model_for().loss([good, ex])


@pytest.mark.parametrize("name", ["width", "unknown-input", "nan-input", "inf-input", "token-range",
                                  "too-long-sequence"])
def test_bad_input_in_generation(name):
    ex, exc, match = BAD[name]
    with pytest.raises(exc, match=match):
        model_for().eval().generate([ex])


def test_error_names_the_example():
    ex, _, _ = BAD["nan-input"]
    with pytest.raises(ChainError, match="example 1: input piece 1"):
        model_for().loss([batch((1,))[0], ex])


def test_empty_batch():
    model = model_for()
    with pytest.raises(ValueError, match="empty batch"):
        model.loss([])
    with pytest.raises(ValueError, match="empty batch"):
        model.generate([])
    with pytest.raises(ValueError, match="empty batch"):
        model.decode([], [])


def test_action_model_rejects_text_output_and_wrong_horizon():
    model = model_for(output="action", mot=True, action_horizon=3)
    text = batch((1,))
    with pytest.raises(ValueError, match="output is text, the model predicts action"):
        model.loss(text)
    wrong = batch((1,), output="action", horizon=5)
    with pytest.raises(ValueError, match="action chunk of 5 steps, the model predicts 3"):
        model.loss(wrong)
    bad_dim = Example(wrong[0].inputs, wrong[0].steps, Piece("action", torch.randn(3, 6)))
    with pytest.raises(ChainError, match=r"actions must have shape \(H, 7\)"):
        model.loss([bad_dim])


def test_decode_needs_one_chain_per_example():
    with pytest.raises(ValueError, match="2 chains for 1 examples"):
        model_for().decode(batch((1,)), [torch.zeros(0, Q, DL)] * 2)


def test_diffusion_warmup_trains_without_the_diffusion_loss_for_its_steps(float64):
    """``diffusion_warmup=0.2`` of 10 steps: steps 0 and 1 of a joint run have no diffusion term (the encoder
    learns the continuation first), step 2 on the full joint objective; inside separate-stage's
    first half it changes nothing; bad values refused."""
    model = model_for(diffusion_warmup=0.2)
    data = batch((1, 2, 3))
    terms = [runs.method_loss(model, data, step, total_steps=10) for step in range(4)]
    assert [float(t.diff.detach()) for t in terms[:2]] == [0.0, 0.0]
    assert all(float(t.diff.detach()) > 0 for t in terms[2:])
    plain = runs.method_loss(model_for(), data, 0, total_steps=10)
    assert float(plain.diff.detach()) > 0
    sep = model_for(diffusion_warmup=0.2, schedule="separate-stage")      # inside its first half:
    sep_diff = [float(runs.method_loss(sep, data, s, total_steps=10).diff.detach()) for s in (1, 4, 5)]
    assert sep_diff[:2] == [0.0, 0.0] and sep_diff[2] > 0
    config(diffusion_warmup=0.2, reasoning=False)                           # no diffusion loss anyway
    for bad in (-0.1, True, 1.0, "0.5"):
        with pytest.raises(ValueError, match="diffusion_warmup"):
            config(diffusion_warmup=bad)
