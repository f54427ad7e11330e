"""ipywidgets explorers for the notebooks: masks (02), interventions (00/04), ODE steps (03).

Each explorer is two parts (STYLE rule 7): a *view*, a plain function from the slider values
to arrays or a dict, which the tests call directly; and a *widget* function that only wires
sliders to that view and draws the result. Nothing is computed in the widget code.

==========================  ==================================  ===========================
view                        returns                             widget
==========================  ==================================  ===========================
:func:`mask_view`           (mask (L, L) bool, labels (L,))     :func:`mask_explorer`
:func:`intervention_view`   dict of answers/actions, K, norms   :func:`intervention_explorer`
:func:`ode_view`            (B, Q, dim) positions at one step   :func:`ode_explorer`
==========================  ==================================  ===========================
"""

from __future__ import annotations

import numpy as np
import torch

from ..interventions import INTERVENTIONS, intervene
from .masks import PASSES, label, layout, plot_mask


# --- views: plain functions ----------------------------------------------------------------
def mask_view(kind: str, K: int = 3, x_len: int = 4, n_query: int = 2, step_len: int = 3,
              target_len: int = 2, y_len: int = 2) -> tuple[np.ndarray, list[str]]:
    """The mask of pass ``kind`` (one of :data:`PASSES`) and the segment label of each of its
    L positions ('x', 'z₁*', 's₂', ...): ``(mask (L, L) bool, labels (L,))``."""
    mask, segs = layout(kind, K=K, x_len=x_len, n_query=n_query, step_len=step_len,
                        target_len=target_len, y_len=y_len)
    labels = [label(seg) for seg in segs for _ in range(seg.length)]
    return np.asarray(mask, dtype=bool), labels


def _chains_norm(chain: torch.Tensor) -> list[float]:
    """Per-block Frobenius norm of a chain (K, Q, d): (K,)."""
    return [float(z.norm()) for z in chain]


@torch.no_grad()
def intervention_view(model, task, index: int = 0, kind: str = "zeroed", n: int = 8,
                      data_seed: int = 0) -> dict:
    """Example ``index`` of ``task.sample(n, data_seed)``: its generated chain and output, and
    the output after intervention ``kind`` (paper App. B.4), paired: one chain generated
    (noise from a generator seeded with ``data_seed``), then both outputs decoded from fresh
    hidden states with the same action noise, so only the chain differs.

    Returns ``kind``, ``index``, ``K`` (generated blocks), ``norms_intact`` /
    ``norms_intervened`` (per-block norms), ``changed`` (whether the chain was altered) and
    for text tasks ``truth``, ``answer_intact``, ``answer_intervened``, ``correct_intact``,
    ``correct_intervened``; for action tasks ``actions_intact`` / ``actions_intervened``
    ((H, A) arrays) and ``action_change`` (their L2 distance).
    """
    if kind not in INTERVENTIONS:
        raise ValueError(f"kind must be one of {INTERVENTIONS}, got {kind!r}")
    if not 0 <= index < n:
        raise ValueError(f"index must be in [0, {n}), got {index}")
    was_training = model.training
    model.eval()
    try:
        examples = task.sample(n, seed=data_seed)
        gen = model.generate(examples, generator=torch.Generator().manual_seed(data_seed), decode=False)
        latents, _ = intervene(gen.latents, kind, seed=data_seed)

        def decode(chains):      # the same action noise for both chains: only the chain differs
            return model.decode(examples, chains, generator=torch.Generator().manual_seed(data_seed + 1))

        before = decode(gen.latents)
        after = before if kind == "intact" else decode(latents)
    finally:
        model.train(was_training)
    before_z, after_z = gen.latents[index], latents[index]
    out = {"kind": kind, "index": index, "K": int(gen.n_blocks[index]),
           "norms_intact": _chains_norm(before_z), "norms_intervened": _chains_norm(after_z),
           "changed": not (before_z.shape == after_z.shape and torch.equal(before_z, after_z))}
    ex = examples[index]
    if model.cfg.output == "text":
        a0, a1 = before.answers[index], after.answers[index]
        out.update(truth=ex.meta.get("answer"), answer_intact=task.vocab.decode(a0),
                   answer_intervened=task.vocab.decode(a1), correct_intact=bool(task.is_correct(ex, a0)),
                   correct_intervened=bool(task.is_correct(ex, a1)))
    else:
        a0 = before.actions[index].float().cpu().numpy()                        # (H, A)
        a1 = after.actions[index].float().cpu().numpy()
        out.update(actions_intact=a0, actions_intervened=a1, action_change=float(np.linalg.norm(a1 - a0)))
    return out


def ode_view(proj, step: int, run=None) -> np.ndarray:
    """Token positions of ``run`` (default: the first) of a :class:`ProjectedPaths` after
    ``step`` ODE steps (clipped to its last state): (B, Q, dim)."""
    run = next(iter(proj.runs)) if run is None else tuple(run)
    p = proj.runs[run]                                                          # (T, B, Q, dim)
    return p[int(np.clip(step, 0, p.shape[0] - 1))]


# --- widgets: sliders wired to the views ----------------------------------------------------
def _plot_in(out, draw) -> None:
    """Redraw ``out`` (an ipywidgets.Output) with the figure ``draw()`` returns."""
    import matplotlib.pyplot as plt
    from IPython.display import display

    out.clear_output(wait=True)
    with out:
        fig = draw()
        display(fig)
        plt.close(fig)


def mask_explorer(K: int = 3):
    """Dropdown for the pass, sliders for K and the block sizes; draws the mask of
    :func:`mask_view` (through :func:`.masks.layout`, which also gives the segment bands)."""
    import ipywidgets as w
    import matplotlib.pyplot as plt

    controls = dict(kind=w.Dropdown(options=PASSES, value="continuation", description="pass"),
                    K=w.IntSlider(K, 0, 6, description="K"),
                    x_len=w.IntSlider(4, 1, 8, description="|x|"),
                    n_query=w.IntSlider(2, 1, 6, description="Q"),
                    step_len=w.IntSlider(3, 1, 6, description="|s_i|"),
                    target_len=w.IntSlider(2, 1, 6, description="|s_i^GT|"),
                    y_len=w.IntSlider(2, 1, 6, description="|y|"))
    out = w.Output()

    def draw(**v):
        mask, segs = layout(v["kind"], K=v["K"], x_len=v["x_len"], n_query=v["n_query"],
                            step_len=v["step_len"], target_len=v["target_len"], y_len=v["y_len"])
        fig, ax = plt.subplots(figsize=(5.2, 5.2))
        plot_mask(mask, segs, ax=ax, title=f"{v['kind']}  (K = {v['K']})")
        return fig

    def update(_=None):
        _plot_in(out, lambda: draw(**{k: c.value for k, c in controls.items()}))

    for c in controls.values():
        c.observe(update, names="value")
    update()
    return w.VBox([w.HBox(list(controls.values())[:4]), w.HBox(list(controls.values())[4:]), out])


def intervention_explorer(model, task, n: int = 8, data_seed: int = 0):
    """Sliders for the example index and the intervention; shows :func:`intervention_view`."""
    import ipywidgets as w

    index = w.IntSlider(0, 0, n - 1, description="example")
    kind = w.Dropdown(options=INTERVENTIONS, value="zeroed", description="intervention")
    out = w.HTML()

    def update(_=None):
        v = intervention_view(model, task, index.value, kind.value, n=n, data_seed=data_seed)
        rows = "".join(f"<tr><td><b>{k}</b></td><td>{_fmt(x)}</td></tr>" for k, x in v.items())
        out.value = f"<table>{rows}</table>"

    index.observe(update, names="value")
    kind.observe(update, names="value")
    update()
    return w.VBox([w.HBox([index, kind]), out])


def _fmt(x) -> str:
    if isinstance(x, np.ndarray):
        return np.array2string(x, precision=2, suppress_small=True, max_line_width=100)
    if isinstance(x, list):
        return "[" + ", ".join(f"{v:.2f}" for v in x) + "]"
    return str(x)


def ode_explorer(proj, example: int = 0):
    """Dropdown for the run (solver x steps), slider for the ODE step; draws the paths of one
    example with the tokens' positions (:func:`ode_view`) at that step marked."""
    import ipywidgets as w
    import matplotlib.pyplot as plt

    from .trajectories import plot_paths

    runs = list(proj.runs)
    run = w.Dropdown(options=[(f"{m} ×{s}", (m, s)) for m, s in runs], value=runs[0], description="run")
    T = max(p.shape[0] for p in proj.runs.values())
    step = w.IntSlider(0, 0, T - 1, description="ODE step")
    ex = w.IntSlider(example, 0, proj.noise.shape[0] - 1, description="example")
    out = w.Output()

    def draw():
        fig = plt.figure(figsize=(5.4, 4.8))
        ax = fig.add_subplot(projection="3d" if proj.dim == 3 else None)
        plot_paths(proj, example=ex.value, runs=[run.value], ax=ax)
        here = ode_view(proj, step.value, run.value)[ex.value]                  # (Q, dim)
        ax.scatter(*here.T, color="#d81b60", s=60, marker="D", label=f"after {step.value} steps")
        ax.legend(fontsize=7, frameon=False)
        return fig

    def update(_=None):
        _plot_in(out, draw)

    for c in (run, step, ex):
        c.observe(update, names="value")
    update()
    return w.VBox([w.HBox([run, step, ex]), out])
