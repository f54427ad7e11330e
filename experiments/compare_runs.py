"""Whether two ``--runs`` folders of ``reproduce`` hold the same runs: for every finished run
folder (``TASK/RUN/seedS`` with a ``metrics.json``) that both hold, its weights tensor by tensor
and its logged losses, and the held-out results its evaluations share.

    python experiments/compare_runs.py runs/before runs/after

One line per run: ``same`` (every weight equal bit for bit, the same logged history and the
same evaluation results) or what differs, then the count. A change meant to leave the training
as it was (a faster data path, a shared prefix, :mod:`unildr_lab.shared_prefix`) should leave
every line ``same``. Shared prefix folders (``prefix-HOST``) are not runs and are skipped. The
exit status is 1 when a run differs, 2 when the folders share no finished run.

``--seconds`` adds each run's ``train_seconds`` in both folders and their ratio (second over
first), then the ratios' mean and range: how much slower or faster the same plan trained, by run
(a forked run's seconds include its shared prefix's, as in ``reproduce``'s rows).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file


def finished(root: Path) -> set[Path]:
    """The finished run folders under ``root``, relative to it."""
    return {m.parent.relative_to(root) for m in root.glob("*/*/seed*/metrics.json")
            if not m.parent.parent.name.startswith("prefix-")}


def differences(a: Path, b: Path) -> list[str]:
    """What differs between run folders ``a`` and ``b`` (empty: the same run)."""
    out = []
    wa, wb = load_file(str(a / "model.safetensors")), load_file(str(b / "model.safetensors"))
    if wa.keys() != wb.keys():
        out.append(f"tensors {sorted(wa.keys() ^ wb.keys())[:3]} in one only")
    unequal = [k for k in sorted(wa.keys() & wb.keys()) if not torch.equal(wa[k], wb[k])]
    if unequal:
        out.append(f"{len(unequal)} weight tensors differ ({unequal[0]}, ...)")
    ha, hb = (json.loads((d / "metrics.json").read_text())["history"] for d in (a, b))
    if ha != hb:
        out.append("logged losses differ")
    for ev in sorted(p.name for p in a.glob("eval-*.json")):
        if (b / ev).exists():
            ra, rb = (json.loads((d / ev).read_text()) for d in (a, b))
            keys = sorted(k for k in ra.keys() & rb.keys() if not k.endswith("seconds")
                          and not k.startswith("decisions_per"))
            if [ra[k] for k in keys] != [rb[k] for k in keys]:
                out.append(f"{ev} differs")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("first", type=Path)
    ap.add_argument("second", type=Path)
    ap.add_argument("--seconds", action="store_true", help="also each run's train_seconds and their ratio")
    args = ap.parse_args(argv)
    common = sorted(finished(args.first) & finished(args.second))
    if not common:
        print(f"{args.first} and {args.second} share no finished run")
        return 2
    bad, ratios = 0, []
    for rel in common:
        diff = differences(args.first / rel, args.second / rel)
        bad += bool(diff)
        line = f"{rel}: {'; '.join(diff) if diff else 'same'}"
        if args.seconds:
            sa, sb = (json.loads((d / rel / "metrics.json").read_text())["train_seconds"]
                      for d in (args.first, args.second))
            ratios.append(sb / sa)
            line += f" | train_seconds {sa:.0f} -> {sb:.0f} s ({ratios[-1]:.2f})"
        print(line)
    print(f"{len(common) - bad} of {len(common)} runs the same")
    if ratios:
        print(f"train_seconds ratio (second / first) over {len(ratios)} runs: mean "
              f"{sum(ratios) / len(ratios):.2f}, {min(ratios):.2f}-{max(ratios):.2f}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
