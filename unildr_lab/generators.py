"""Latent generators: how the reasoner learns to produce the next thought block
(``docs/design.md#variants``).

Each generator is a small strategy object; the model never tests which one it has.

* :class:`FlowGenerator` (the method, paper Eq. 4): the noisy block is
  ``z_i^t = (1 - t) eps_i + t sg(z_i*)``, the network predicts the velocity, the loss is
  ``||v_hat_i - sg(z_i* - eps_i)||^2``, and sampling integrates ``dz/dt = v`` from
  ``t = 0`` to ``1`` (one trajectory, no guidance).
* :class:`RegressionGenerator` (``l2`` / ``cosine`` ablations, App. B.3): the block
  positions get a fixed input (zeros at ``t = 0``) and the network predicts the clean block
  directly, trained with squared L2 or ``1 - cos``; sampling is one forward pass.

``predict(z (N, Q, d), t (N,)) -> (N, Q, d)`` is the only thing a generator knows of the
network (as in facebookresearch/flow_matching: the method never sees the model). The action
head integrates its chunks with a :class:`FlowGenerator` too (:mod:`.action_head`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from . import flow
from .config import FLOW_PREDICTIONS
from .numerics import at_least_f32


@dataclass
class NoisyBlocks:
    """Training inputs and targets of the noisy positions; all (N, Q, d) except t (N,)."""

    z_in: Tensor
    t: Tensor
    target: Tensor


Predict = Callable[[Tensor, Tensor], Tensor]


class FlowGenerator:
    """Flow matching (paper Eq. 4). ``prediction`` is what the network's head outputs:

    - ``"velocity"``: ``v_hat`` itself;
    - ``"clean"``: the clean block ``z_hat``, turned into the velocity of the straight path
      through ``z_t``, ``v_hat = (z_hat - z_t) / max(1 - t, T_MIN)`` (x-prediction, as in
      Li & He 2025, "Back to Basics: Let Denoising Generative Models Denoise"). The loss is
      the same velocity loss and sampling the same ODE; only what the network has to output
      differs. At ``t = 0`` the velocity head must output ``E[z*|x] - eps``, i.e. copy the
      noise through while it learns the conditional mean; the clean head outputs
      ``E[z*|x]`` and never sees the noise in its target, an easier target to learn
      (the tabletop preset uses it; see that task's design notes).
    """

    name = "flow"
    T_MIN = 0.05          # 1 - t is clamped here: the velocity of a clean prediction stays finite

    def __init__(self, prediction: str = "velocity"):
        if prediction not in FLOW_PREDICTIONS:
            raise ValueError(f"flow prediction must be one of {FLOW_PREDICTIONS}, got {prediction!r}")
        self.prediction = prediction

    def velocity(self, out: Tensor, z_t: Tensor, t: Tensor) -> Tensor:
        """The network's output (N, Q, d) at ``z_t`` (N, Q, d), time ``t`` (N,) -> velocity."""
        if self.prediction == "velocity":
            return out
        left = (1 - t).clamp(min=self.T_MIN).reshape(-1, *([1] * (out.dim() - 1)))
        return (out - z_t) / left

    def trajectory_length(self, steps: int) -> int:
        return steps + 1

    def training_inputs(self, z_star: Tensor, samples: int = 1,
                        seeds: list[int] | None = None) -> NoisyBlocks:
        """Noisy blocks of ``z_star`` (N, Q, d); ``samples = M``: M independent draws of every
        block, copy-major (row m * N + n is draw m of block n), (M * N, Q, d).

        The noise source: torch's global RNG, or with ``seeds`` (one int per block) block n's
        draws from its own ``torch.Generator().manual_seed(seeds[n])`` (:func:`seeded_noise`)."""
        if seeds is not None:
            return self._seeded_inputs(z_star, samples, seeds)
        z_star = z_star.detach()                                          # sg(z*)
        if samples > 1:
            z_star = z_star.repeat(samples, *([1] * (z_star.dim() - 1)))
        eps = torch.randn_like(z_star)                                    # eps_i ~ N(0, I)
        t = torch.rand(z_star.shape[0], device=z_star.device, dtype=z_star.dtype)  # t_i ~ U[0,1]
        return NoisyBlocks(flow.interpolate(eps, z_star, t), t, flow.velocity_target(eps, z_star))

    def _seeded_inputs(self, z_star: Tensor, samples: int, seeds: list[int]) -> NoisyBlocks:
        z = z_star.detach()                                                        # sg(z*)  (N, Q, d)
        if len(seeds) != z.shape[0]:
            raise ValueError(f"{len(seeds)} noise seeds for {z.shape[0]} thought blocks")
        eps, t = seeded_noise(seeds, z.shape[1:], samples)
        eps, t = eps.to(z), t.to(z)                                                # (M * N, Q, d), (M * N,)
        z = z.repeat(samples, *([1] * (z.dim() - 1)))                             # copy-major
        return NoisyBlocks(flow.interpolate(eps, z, t), t, flow.velocity_target(eps, z))

    def loss(self, pred: Tensor, nb: NoisyBlocks) -> Tensor:
        if self.prediction == "velocity":
            return F.mse_loss(at_least_f32(pred), at_least_f32(nb.target))
        # clean: ||z_hat - z*||^2 = (1 - t)^2 ||v_hat - v*||^2, the velocity loss without the
        # 1 / (1 - t)^2 weight that would drown the t ~ 0 blocks (the ones that read x)
        left = (1 - at_least_f32(nb.t)).reshape(-1, *([1] * (pred.dim() - 1)))
        z_star = at_least_f32(nb.z_in) + left * at_least_f32(nb.target)
        return F.mse_loss(at_least_f32(pred), z_star)

    def estimate(self, pred: Tensor, nb: NoisyBlocks) -> Tensor:
        """The clean block the head's output ``pred`` at the training inputs implies:
        ``z_hat`` itself, or ``z_t + (1 - t) v_hat`` for the velocity head. (N, Q, d)"""
        if self.prediction == "clean":
            return pred
        return nb.z_in + (1 - nb.t).reshape(-1, *([1] * (pred.dim() - 1))) * pred

    def sample(self, predict: Predict, noise: Tensor, steps: int, method: str,
               return_trajectory: bool = False) -> Tensor:
        def velocity(z: Tensor, t: Tensor) -> Tensor:
            return self.velocity(predict(z, t), z, t)
        return flow.integrate(velocity, noise, steps, method, return_trajectory)


def seeded_noise(seeds: list[int], shape, samples: int = 1) -> tuple[Tensor, Tensor]:
    """Flow noise drawn per block, the same however the blocks are split over processes or
    resumed (:mod:`.distributed`): block n's ``samples`` draws of ``eps ~ N(0, I)`` (``shape``)
    and ``t ~ U[0, 1]`` come in turn from ``torch.Generator().manual_seed(seeds[n])``.
    Returns eps (M * N, *shape) and t (M * N,), copy-major like :meth:`FlowGenerator.training_inputs`."""
    eps = [[] for _ in range(samples)]
    t = [[] for _ in range(samples)]
    for s in seeds:                     # block n's M draws come from its own seed, in turn
        g = torch.Generator().manual_seed(s)
        for m in range(samples):
            eps[m].append(torch.randn(shape, generator=g))
            t[m].append(torch.rand((), generator=g))
    return torch.stack([e for copy in eps for e in copy]), torch.stack([u for copy in t for u in copy])


class RegressionGenerator:
    def __init__(self, name: str):
        if name not in ("l2", "cosine"):
            raise ValueError(f"regression generator must be 'l2' or 'cosine', got {name!r}")
        self.name = name

    def trajectory_length(self, steps: int) -> int:
        return 2          # the fixed input, then the one-shot prediction

    def training_inputs(self, z_star: Tensor, samples: int = 1,
                        seeds: list[int] | None = None) -> NoisyBlocks:
        """The fixed inputs and the clean targets; nothing is drawn, so ``seeds`` go unused."""
        if samples != 1:   # nothing is drawn: every copy would be the same
            raise ValueError(f"the {self.name} generator draws no noise: diffusion samples must be 1, "
                             f"got {samples}")
        z_star = z_star.detach()
        N = z_star.shape[0]
        return NoisyBlocks(torch.zeros_like(z_star), z_star.new_zeros(N), z_star)

    def loss(self, pred: Tensor, nb: NoisyBlocks) -> Tensor:
        target = at_least_f32(nb.target)
        if self.name == "l2":
            return F.mse_loss(at_least_f32(pred), target)
        return (1 - F.cosine_similarity(at_least_f32(pred), target, dim=-1)).mean()

    def estimate(self, pred: Tensor, nb: NoisyBlocks) -> Tensor:
        """The block the regression predicts (for ``cosine``, on the latent sphere as sampled)."""
        if self.name == "cosine":
            return F.normalize(pred, dim=-1) * math.sqrt(pred.shape[-1])
        return pred

    def sample(self, predict: Predict, noise: Tensor, steps: int, method: str,
               return_trajectory: bool = False) -> Tensor:
        z0 = torch.zeros_like(noise)
        z = predict(z0, noise.new_zeros(noise.shape[0]))
        if self.name == "cosine":  # cosine fixes only the direction: put it on the latent sphere
            z = F.normalize(z, dim=-1) * math.sqrt(z.shape[-1])
        return torch.stack((z0, z)) if return_trajectory else z


def make_generator(name: str, prediction: str = "velocity"):
    """The generator ``name`` (``flow_prediction`` only applies to flow)."""
    return FlowGenerator(prediction) if name == "flow" else RegressionGenerator(name)
