"""Where a latent reasoner loses accuracy: teacher chain vs generated chain, block by block.

``chain_diagnostics(model, task)`` answers, on held-out examples of a text-output task:

* ``teacher_forced``: accuracy of the answer decoded from the *encoded teacher* chain ``z*``
  (an upper bound for the generator: what the chain could carry);
* ``generated``: accuracy with the generated chain (what ``evaluate`` reports);
* ``block_rel_err[k]``: mean of ``||z_k - z_k*||^2 / ||z_k*||^2`` with the chain generated for
  exactly the teacher's K blocks; about ``1 - 1/spread`` or more means block k is no better
  than a guess of the mean;
* ``z_spread``: variance of ``z*`` across examples per feature (near 0: the encoder collapsed,
  the chain carries nothing);
* ``target_floor[m]``: per-feature variance across examples of the continuous teacher targets
  of modality m, i.e. the continuation loss of predicting their mean. A continuation loss
  near this floor means those targets were not learned.
"""

from __future__ import annotations

import torch

from .seeds import HELD_OUT_SEED


@torch.no_grad()
def chain_diagnostics(model, task, n: int = 200, data_seed: int = HELD_OUT_SEED, seed: int = 0) -> dict:
    if model.cfg.output != "text" or not model.cfg.reasoning:
        raise ValueError("chain_diagnostics needs a text-output model with a latent chain")
    model.eval()
    examples = task.sample(n, seed=data_seed)
    z_star = model.encode(examples)                                               # [(K, Q, d)]
    teacher = model.decode(examples, z_star).answers
    gen = model.generate(examples, generator=torch.Generator().manual_seed(seed))
    forced = model.generate(examples, generator=torch.Generator().manual_seed(seed),
                            force_blocks=[ex.n_steps for ex in examples], decode=False)
    errs: dict[int, list[float]] = {}
    for zs, zg in zip(z_star, forced.latents, strict=True):
        for k in range(zs.shape[0]):
            errs.setdefault(k + 1, []).append(float((zg[k] - zs[k]).pow(2).mean() / zs[k].pow(2).mean()))
    flat = torch.cat([z.reshape(z.shape[0], -1) for z in z_star])                 # (N_blocks, Q*d)
    by_mod: dict[str, list[torch.Tensor]] = {}
    for ex in examples:
        for s in ex.steps:
            if s.modality != "text":
                by_mod.setdefault(s.modality, []).append(s.gt.float().reshape(-1, s.gt.shape[-1]))
    floor = {}
    for m, rows in by_mod.items():
        if len({r.shape for r in rows}) == 1:
            floor[m] = float(torch.stack(rows).var(0).mean())                     # per position and feature
        else:
            floor[m] = float(torch.cat(rows).var(0).mean())
    def acc(answers):
        return sum(bool(task.is_correct(e, a)) for e, a in zip(examples, answers, strict=True)) / n
    return {"n": n, "data_seed": data_seed, "teacher_forced": acc(teacher), "generated": acc(gen.answers),
            "block_rel_err": {k: sum(v) / len(v) for k, v in sorted(errs.items())},
            "z_spread": float(flat.var(0).mean()), "target_floor": floor}
