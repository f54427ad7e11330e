"""Closed-loop rollouts of a trained model in the tabletop simulator, and its control rate.

:class:`Policy` turns observations into actions for a batch of environments:

- the **latent policy** (``cfg.reasoning``): every ``reason_every`` decisions (paper: 4) it
  encodes the observation and generates the chain ``[x; z_1..z_K]`` (docs/design.md#inference; with an
  intervention the chain is changed and the prefix rebuilt from it, App. B.4); each
  decision then decodes an action chunk from that cached prefix, reading the current robot
  state as output context, and executes its first action (no chunking, as the paper's timing);
- the **direct policy** (``reasoning=False``): the same network without reasoning updates;
  it re-encodes the observation at every decision.

:func:`rollout` steps every environment of a batch together (finished ones are kept in the
batch and ignored); :func:`control_rate` times decisions at batch size 1 (the paper's
inference-speed protocol: observation encoding, reasoning updates and action prediction
are timed; rendering, point-cloud sampling and simulator stepping are not).
Noise comes from one ``torch.Generator`` seeded by the caller, so runs are repeatable and
the intact and intervened conditions start from the same draws.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm.auto import tqdm

from ...chain import Example, Piece
from ...interventions import INTERVENTIONS, intervene
from ...sampler import decode_output, generate_chain, start_prefix
from ...seeds import HELD_OUT_SEED
from .families import instruction, success
from .scene import Scene
from .sim import ACTION_DIM, TabletopEnv


@dataclass
class Episode:
    """One rollout. ``n_blocks``: chain length K at each reasoning update; ``scenes`` (T + 1)
    and ``actions`` (T, 7) only when recorded."""

    seed: int
    family: str
    instruction: str
    hops: int = 0
    success: bool = False
    steps: int = 0
    n_blocks: list[int] = field(default_factory=list)
    scenes: list[Scene] | None = None
    actions: np.ndarray | None = None


@dataclass
class Rollout:
    """A batch of rollouts. ``unchanged`` counts chains the intervention could not alter
    (over all reasoning updates); ``seconds`` is the wall time of the whole batch."""

    episodes: list[Episode]
    intervention: str
    reason_every: int
    unchanged: int = 0
    seconds: float = 0.0

    @property
    def success(self) -> np.ndarray:
        """(B,) bool."""
        return np.array([e.success for e in self.episodes], dtype=bool)

    @property
    def by_family(self) -> dict[str, float]:
        out: dict[str, list[bool]] = {}
        for e in self.episodes:
            out.setdefault(e.family, []).append(e.success)
        return {f: float(np.mean(v)) for f, v in out.items()}

    @property
    def by_hops(self) -> dict[str, float]:
        """Success of the ``relay`` rollouts by hop count (keys "1", "2", ...)."""
        out: dict[int, list[bool]] = {}
        for e in self.episodes:
            if e.family == "relay":
                out.setdefault(e.hops, []).append(e.success)
        return {str(h): float(np.mean(out[h])) for h in sorted(out)}

    @property
    def mean_steps(self) -> float:
        return float(np.mean([e.steps for e in self.episodes]))


class Policy:
    """Batched controller around a trained action model (see the module docstring)."""

    def __init__(self, model, task, intervention: str = "intact", reason_every: int = 4,
                 generator: torch.Generator | None = None, seed: int = 0):
        if model.cfg.output != "action":
            raise ValueError("Policy needs a model with output='action'")
        if intervention not in INTERVENTIONS:
            raise ValueError(f"intervention must be one of {INTERVENTIONS}, got {intervention!r}")
        if reason_every < 1:
            raise ValueError(f"reason_every must be >= 1, got {reason_every}")
        self.model, self.task = model, task
        self.reasoning = bool(model.cfg.reasoning)
        self.every = reason_every if self.reasoning else 1   # direct: re-encode every decision
        self.intervention = intervention
        self.generator = generator
        self.seed = seed
        H = model.cfg.action_horizon
        self._dummy = Piece("action", torch.zeros(H, ACTION_DIM))    # y is not read at inference
        self.reset()

    def reset(self) -> None:
        self.decisions = 0
        self.updates = 0
        self.unchanged = 0
        self.prefix = None
        self.n_blocks: list[int] = []
        self._x: list[Example] = []

    @property
    def needs_observation(self) -> bool:
        """Whether the next :meth:`act` encodes a full observation (a reasoning update)."""
        return self.decisions % self.every == 0

    @torch.no_grad()
    def _reason(self, obs, instructions: list[str]) -> None:
        task, model = self.task, self.model
        self._x = [Example(task.inputs(task.encode(o), text), [], self._dummy)
                   for o, text in zip(obs, instructions, strict=True)]
        gen, prefix = generate_chain(model, self._x, generator=self.generator)
        if self.reasoning and self.intervention != "intact":
            latents, unchanged = intervene(gen.latents, self.intervention, seed=self.seed + self.updates)
            self.unchanged += unchanged
            prefix = start_prefix(model, self._x, latents)
        self.prefix = prefix
        self.n_blocks = gen.n_blocks.tolist()
        self.updates += 1

    @torch.no_grad()
    def act(self, obs, instructions: list[str]) -> np.ndarray:
        """Observations (B) and instruction texts (B) -> simulator actions (B, 7) float64.

        A reasoning update needs full observations (image and cloud); otherwise only the
        states are read."""
        if self.needs_observation:
            self._reason(obs, instructions)
        task = self.task
        ctx = [Example(x.inputs, [], self._dummy, output_context=[Piece("state", task.encode_state(o.state))])
               for x, o in zip(self._x, obs, strict=True)]
        _, chunk = decode_output(self.model, self.prefix, ctx, self.generator)        # (B, H, 7)
        self.decisions += 1
        poses = self.task.unnormalise(chunk[:, 0].float()).double().numpy()        # (B, 7) targets
        return task.to_sim_actions(poses, np.stack([o.state for o in obs]))         # (B, 7) deltas


def rollout(model, task, seeds: list[int], families: list[str], intervention: str = "intact",
            reason_every: int | None = None, max_steps: int | None = None,
            generator: torch.Generator | None = None, record: bool = False,
            progress: bool = False, seed: int = 0) -> Rollout:
    """Run one environment per ``(seeds[b], families[b])`` until success or its step limit
    (``max_steps``, default the task's per-family limit), all stepping together."""
    if len(seeds) != len(families) or not seeds:
        raise ValueError(f"need one family per seed (got {len(seeds)} seeds, {len(families)} families)")
    model.eval()
    every = task.cfg.reason_every if reason_every is None else reason_every
    policy = Policy(model, task, intervention, every, generator, seed)
    envs = [TabletopEnv(task.eval_sim_config) for _ in seeds]
    scenes = [env.reset(int(s), f) for env, s, f in zip(envs, seeds, families, strict=True)]
    eps = [Episode(int(s), f, instruction(sc), sc.hops)
           for s, f, sc in zip(seeds, families, scenes, strict=True)]
    if record:
        for e, sc in zip(eps, scenes, strict=True):
            e.scenes, e.actions = [sc], []
    limits = [task.max_steps(f) if max_steps is None else max_steps for f in families]
    done = [False] * len(seeds)
    obs = [None] * len(seeds)
    last_full = [None] * len(seeds)
    t0 = time.perf_counter()
    for _ in tqdm(range(max(limits)), disable=not progress, desc="rollout", leave=False):
        if all(done):
            break
        full = policy.needs_observation
        for b, sc in enumerate(scenes):
            if not done[b]:
                obs[b] = task.observe(sc, eps[b].seed, full=full)
                if full:
                    last_full[b] = obs[b]
            elif full:
                obs[b] = last_full[b]          # ignored, but keeps the batch whole
        actions = policy.act(obs, [e.instruction for e in eps])                    # (B, 7)
        if full:
            for b in range(len(eps)):
                if not done[b]:
                    eps[b].n_blocks.append(policy.n_blocks[b])
        for b, env in enumerate(envs):
            if done[b]:
                continue
            scenes[b] = env.step(actions[b])
            e = eps[b]
            e.steps += 1
            if record:
                e.scenes.append(scenes[b])
                e.actions.append(actions[b].astype(np.float32))
            if success(scenes[b]):
                e.success, done[b] = True, True
            elif e.steps >= limits[b]:
                done[b] = True
    if record:
        for e in eps:
            e.actions = np.stack(e.actions) if e.actions else np.zeros((0, ACTION_DIM), np.float32)
    return Rollout(eps, intervention, every, policy.unchanged, time.perf_counter() - t0)


@dataclass
class ControlRate:
    """Decisions per second at batch size 1: ``decisions`` timed in ``seconds`` (policy time
    only), with ``updates`` reasoning updates among them."""

    decisions_per_second: float
    decisions: int
    seconds: float
    updates: int


def control_rate(model, task, seed: int = 0, warmup: int = 20, decisions: int = 160,
                 reason_every: int | None = None, intervention: str = "intact") -> ControlRate:
    """Time ``decisions`` decisions after ``warmup`` untimed ones, one environment at a time
    (held-out scenes from ``seed``, families in turn; a finished episode starts the next).

    Timed: the policy's :meth:`Policy.act` (frozen encoders, reasoning updates, action
    prediction). Not timed: rendering, point-cloud sampling, simulator stepping.
    """
    model.eval()
    every = task.cfg.reason_every if reason_every is None else reason_every
    gen = torch.Generator().manual_seed(seed)
    policy = Policy(model, task, intervention, every, gen, seed)
    seeds, fams = task.eval_episodes(64, seed)
    ep, env, scene, steps = -1, TabletopEnv(task.eval_sim_config), None, 0
    timed, updates = 0.0, 0
    for i in range(warmup + decisions):
        if scene is None or success(scene) or steps >= task.max_steps(fams[ep % len(fams)]):
            ep += 1
            scene, steps = env.reset(seeds[ep % len(seeds)], fams[ep % len(fams)]), 0
            policy.reset()
        full = policy.needs_observation
        o = task.observe(scene, seeds[ep % len(seeds)], full=full)
        text = instruction(scene)
        t = time.perf_counter()
        a = policy.act([o], [text])
        dt = time.perf_counter() - t
        if i >= warmup:
            timed += dt
            updates += int(full)
        scene = env.step(a[0])
        steps += 1
    return ControlRate(decisions / timed, decisions, timed, updates)


def evaluate_rollouts(model, task, n: int = 100, data_seed: int = HELD_OUT_SEED, intervention: str = "intact",
                      progress: bool = False, batch_size: int = 100, timing: bool = True,
                      timed_decisions: int = 160) -> dict:
    """Success of ``n`` held-out rollouts (families in turn) and the control rate.

    Returns ``success`` (overall), ``by_task`` (per family), ``n_by_task``, ``by_hops`` and
    ``n_by_hops`` (``relay`` rollouts by hop count), ``n_rollouts``,
    ``mean_steps``, ``mean_blocks`` (chain length per reasoning update), ``unchanged``,
    ``decisions_per_second`` (batch size 1, ``timed_decisions`` after 20 warm-up ones,
    :func:`control_rate`; None with ``timing=False``),
    ``intervention``, ``data_seed``, ``reason_every``, ``seconds`` and ``correct`` (per rollout).
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    seeds, fams = task.eval_episodes(n, data_seed)
    gen = torch.Generator().manual_seed(data_seed)
    t0 = time.perf_counter()
    episodes, unchanged = [], 0
    for start in range(0, n, batch_size):
        r = rollout(model, task, seeds[start: start + batch_size], fams[start: start + batch_size],
                    intervention=intervention, generator=gen, progress=progress,
                    seed=data_seed + start)
        episodes += r.episodes
        unchanged += r.unchanged
    res = Rollout(episodes, intervention, task.cfg.reason_every, unchanged)
    blocks = [k for e in episodes for k in e.n_blocks]
    rate = (control_rate(model, task, seed=data_seed, decisions=timed_decisions, intervention=intervention)
            if timing else None)
    by_task = res.by_family
    return {
        "success": float(res.success.mean()),
        "by_task": {f: by_task[f] for f in task.cfg.families if f in by_task},
        "n_by_task": {f: fams.count(f) for f in task.cfg.families if f in fams},
        "by_hops": res.by_hops,
        "n_by_hops": {h: sum(e.family == "relay" and str(e.hops) == h for e in episodes)
                      for h in res.by_hops},
        "n_rollouts": n,
        "mean_steps": res.mean_steps,
        "mean_blocks": float(np.mean(blocks)) if blocks else 0.0,
        "unchanged": unchanged,
        "decisions_per_second": None if rate is None else rate.decisions_per_second,
        "intervention": intervention,
        "data_seed": data_seed,
        "reason_every": task.cfg.reason_every,
        "seconds": time.perf_counter() - t0,
        "correct": [bool(c) for c in res.success],
    }
