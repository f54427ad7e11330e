"""Flow matching against closed forms (docs/design.md#conventions: t = 0 is noise, t = 1 is data)."""

from __future__ import annotations

import math

import pytest
import torch

from unildr_lab import flow

SHAPES = [(3,), (2, 5), (4, 2, 3)]
METHODS = flow.METHODS          # the solvers of flow.integrate, one definition


def pair(shape, dtype=torch.float64):
    g = torch.Generator().manual_seed(7)
    return torch.randn(shape, generator=g, dtype=dtype), torch.randn(shape, generator=g, dtype=dtype)


# --- interpolation and target -------------------------------------------------------------------

@pytest.mark.parametrize("shape", SHAPES)
def test_interpolation_endpoints(shape):
    eps, data = pair(shape)
    assert torch.equal(flow.interpolate(eps, data, 0.0), eps)           # t = 0 is noise
    assert torch.equal(flow.interpolate(eps, data, 1.0), data)          # t = 1 is data
    assert torch.equal(flow.interpolate(eps, data, torch.tensor(0.0)), eps)
    assert torch.equal(flow.interpolate(eps, data, torch.ones(shape[0])), data)
    mid = flow.interpolate(eps, data, 0.25)
    torch.testing.assert_close(mid, 0.75 * eps + 0.25 * data)


@pytest.mark.parametrize("shape", SHAPES)
def test_per_batch_time(shape):
    eps, data = pair(shape)
    t = torch.linspace(0, 1, shape[0], dtype=torch.float64)
    z = flow.interpolate(eps, data, t)
    for b in range(shape[0]):
        torch.testing.assert_close(z[b], (1 - t[b]) * eps[b] + t[b] * data[b])
    assert torch.equal(z[0], eps[0])
    assert torch.equal(z[-1], data[-1])


@pytest.mark.parametrize("shape", SHAPES)
def test_velocity_target_is_the_path_derivative(shape):
    eps, data = pair(shape)
    v = flow.velocity_target(eps, data)
    assert torch.equal(v, data - eps)
    h = 1e-6     # float64 and z_t linear in t: no truncation error, only roundoff, |z| u / h + the
    # rounding of t +- h (u t / h relative) = 4 * 1.1e-16 / 1e-6 ~ 5e-10; the tolerance is 2e3 above it
    for t in (0.1, 0.5, 0.9):
        fd = (flow.interpolate(eps, data, t + h) - flow.interpolate(eps, data, t - h)) / (2 * h)
        torch.testing.assert_close(fd, v, rtol=1e-6, atol=1e-6)


def test_shape_errors():
    eps, data = pair((3, 4))
    with pytest.raises(ValueError, match=r"noise \(3, 4\) and data \(3, 5\)"):
        flow.interpolate(eps, torch.zeros(3, 5, dtype=eps.dtype), 0.5)
    with pytest.raises(ValueError, match="differ in shape"):
        flow.velocity_target(eps, data[:2])
    with pytest.raises(ValueError, match="t has 2 entries for a batch of 3"):
        flow.interpolate(eps, data, torch.rand(2))


# --- the integrator -----------------------------------------------------------------------------

@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("steps", [1, 3, 10])
@pytest.mark.parametrize("shape", SHAPES)
def test_constant_velocity_is_exact(method, steps, shape):
    """The straight path of flow matching: every solver lands on the data."""
    eps, data = pair(shape)
    v = flow.velocity_target(eps, data)
    z1 = flow.integrate(lambda z, t: v, eps, steps, method)
    # float64, no reductions: <= 10 steps of <= 3 roundings of |z| + h |v| <= 10 each: 3.3e-14
    torch.testing.assert_close(z1, data, rtol=0, atol=1e-12)


def grow(z, t):
    """dz/dt = 2 t z: z(t) = eps * exp(t^2) (depends on t, so it checks the times passed)."""
    return 2 * t.reshape(-1, *[1] * (z.dim() - 1)) * z


def rotate(z, t):
    """dz/dt = (pi/2) J z on channel pairs: z(t) is eps rotated by pi t / 2, z(1) = J eps."""
    x, y = z[..., 0::2], z[..., 1::2]
    return math.pi / 2 * torch.stack((-y, x), dim=-1).flatten(-2)


FIELDS = {
    "grow": (grow, lambda eps: eps * math.e),
    "rotate": (rotate, lambda eps: torch.stack((-eps[..., 1::2], eps[..., 0::2]), -1).flatten(-2)),
}


def error(field, method, steps, shape=(4, 6)):
    fn, exact = FIELDS[field]
    eps, _ = pair(shape)
    return float((flow.integrate(fn, eps, steps, method) - exact(eps)).abs().max())


@pytest.mark.parametrize("field", FIELDS)
@pytest.mark.parametrize("method,steps,tol", [("euler", 400, 5e-2), ("midpoint", 100, 1e-3),
                                              ("heun", 100, 1e-3)])
def test_reaches_the_closed_form_endpoint(field, method, steps, tol):
    """The tolerances bound the methods' truncation errors (measured: grow 2.6e-2 / 5.2e-4 / 2.1e-4,
    rotate 7.2e-3 / 1.5e-4 / 1.5e-4), the same on every processor: float64 roundoff, <= steps *
    3 u * max|z| ~ 1e-13, is ten orders below them. The same holds for the order and Euler tests."""
    assert error(field, method, steps) < tol


@pytest.mark.parametrize("field", FIELDS)
@pytest.mark.parametrize("method,order", [("euler", 1), ("midpoint", 2), ("heun", 2)])
def test_convergence_order(field, method, order):
    """Halving the step divides the error by about 2 ** order."""
    ratio = error(field, method, 40) / error(field, method, 80)
    assert 2 ** order * 0.85 < ratio < 2 ** order * 1.15


@pytest.mark.parametrize("field", FIELDS)
@pytest.mark.parametrize("method", ["midpoint", "heun"])
def test_second_order_beats_euler(field, method):
    assert error(field, method, 10) < 0.1 * error(field, "euler", 10)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("shape", SHAPES)
def test_trajectory(method, shape):
    eps, _ = pair(shape)
    traj = flow.integrate(grow, eps, 5, method, return_trajectory=True)
    assert traj.shape == (6, *shape)
    assert torch.equal(traj[0], eps)
    assert torch.equal(traj[-1], flow.integrate(grow, eps, 5, method))


@pytest.mark.parametrize("method,evals", [("euler", 1), ("midpoint", 2), ("heun", 2)])
def test_time_passed_to_velocity(method, evals):
    """velocity_fn gets t as (B,), the same for every row, at the solver's nodes in [0, 1]."""
    eps, _ = pair((3, 2))
    seen = []

    def fn(z, t):
        assert t.shape == (3,) and t.dtype == eps.dtype
        assert torch.equal(t, t[:1].expand(3))
        seen.append(float(t[0]))
        return z

    flow.integrate(fn, eps, 4, method)
    assert len(seen) == 4 * evals
    expected = {"euler": [0, .25, .5, .75], "midpoint": [0, .125, .25, .375, .5, .625, .75, .875],
                "heun": [0, .25, .25, .5, .5, .75, .75, 1.0]}[method]
    assert seen == pytest.approx(expected)


@pytest.mark.parametrize("method", ["rk4", "Euler", ""])
def test_bad_method(method):
    with pytest.raises(ValueError, match="method must be one of"):
        flow.integrate(grow, torch.zeros(2, 3), 4, method)


@pytest.mark.parametrize("steps", [0, -3, 2.5, True])
def test_bad_steps(steps):
    with pytest.raises(ValueError, match="steps must be a positive integer"):
        flow.integrate(grow, torch.zeros(2, 3), steps)


@pytest.mark.parametrize("method", ["euler", "midpoint"])
def test_against_torchdiffeq(method):
    torchdiffeq = pytest.importorskip("torchdiffeq")
    eps, _ = pair((3, 4))
    grid = torch.linspace(0, 1, 9, dtype=eps.dtype)
    ref = torchdiffeq.odeint(lambda t, z: grow(z, t.expand(z.shape[0])), eps, grid, method=method)
    ours = flow.integrate(grow, eps, 8, method, return_trajectory=True)
    # float64, the same 8 steps in another order of operations: <= 8 * 4 u * e ~ 1e-14 relative
    torch.testing.assert_close(ours, ref, rtol=1e-10, atol=1e-10)


# --- the flow generator's two parameterisations (generators.FlowGenerator) ---------------

@pytest.mark.parametrize("prediction", ["velocity", "clean"])
def test_exact_prediction_has_zero_loss(prediction):
    """The head output that is exactly right (v* or z*) scores zero under the velocity loss."""
    from unildr_lab.generators import FlowGenerator, NoisyBlocks

    gen = FlowGenerator(prediction)
    g = torch.Generator().manual_seed(0)
    z, eps = torch.randn(64, 4, 8, generator=g), torch.randn(64, 4, 8, generator=g)
    t = torch.rand(64, generator=g) * (1 - gen.T_MIN)      # beyond 1 - T_MIN the clean velocity is clamped
    nb = NoisyBlocks(flow.interpolate(eps, z, t), t, flow.velocity_target(eps, z))
    out = nb.target if prediction == "velocity" else z
    if prediction == "velocity":                # mse(v*, v*): the same tensor on both sides
        assert float(gen.loss(out, nb)) == 0.0
    else:
        # the loss compares z with z_t + (1 - t) v* rebuilt in float32 (u = 2^-24): z_t carries
        # <= 2u (|eps| + |z|), the rebuild <= 3u (|eps| + |z|) more, and fl(1 - t) + t = 1 + <= u:
        # |z_hat - z| <= 6.1 u (|eps| + |z|) per element (the loss reuses z_t's fl(1 - t)).
        u = 2.0 ** -24
        bound = float(((7 * u * (eps.abs() + z.abs())) ** 2).mean())
        assert float(gen.loss(out, nb)) <= bound
    # a shift of 0.1 costs 0.1^2, up to 2 * 0.1 * the roundoff above (relative 1e-4 at most)
    assert float(gen.loss(out + 0.1, nb)) == pytest.approx(0.01, rel=1e-3)


def test_clean_prediction_velocity_and_sampling():
    """v_hat = (z_hat - z_t) / (1 - t); a head that always outputs the same clean block sends
    every Euler path exactly there (the last step lands on it)."""
    from unildr_lab.generators import FlowGenerator

    gen = FlowGenerator("clean")
    z_t, out = torch.randn(3, 2, 5), torch.randn(3, 2, 5)
    t = torch.tensor([0.0, 0.5, 0.99])
    v = gen.velocity(out, z_t, t)
    torch.testing.assert_close(v[0], out[0] - z_t[0])
    torch.testing.assert_close(v[1], (out[1] - z_t[1]) / 0.5)
    torch.testing.assert_close(v[2], (out[2] - z_t[2]) / gen.T_MIN)        # clamped near t = 1
    target = torch.randn(2, 5)
    for steps in (1, 3, 10):    # the last step z + dt (c - z) / fl(1 - t): a few float32 ulps of
        # |c| + |z| <= 10, <= 5 u * 10 = 3e-6, under assert_close's float32 atol of 1e-5
        end = gen.sample(lambda z, t: target.expand_as(z), torch.randn(4, 2, 5), steps, "euler")
        torch.testing.assert_close(end, target.expand(4, 2, 5))
    # the velocity head is the identity on the network output
    assert FlowGenerator("velocity").velocity(out, z_t, t) is out


def test_bad_flow_prediction():
    from unildr_lab.config import UniLaDiRConfig
    from unildr_lab.generators import FlowGenerator

    with pytest.raises(ValueError, match="flow prediction"):
        FlowGenerator("noise")
    with pytest.raises(ValueError, match="flow_prediction"):
        UniLaDiRConfig(flow_prediction="noise")
