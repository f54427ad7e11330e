"""The training data of a tabletop task: its expert demos and every demo frame through the frozen
encoders, made once per process and kept on disk between processes.

Rendering and encoding the demo frames is most of a run's data time, and it is the same for
every variant and training seed of one data configuration (the demos depend on the task config,
not on the model). So :class:`TrainingData` keeps them in the frame cache: one safetensors file
per data configuration under ``$UNILDR_CACHE/tabletop`` (default ``~/.cache/unildr_lab``;
``UNILDR_CACHE=off`` keeps nothing on disk). The next run of any variant or seed with that data,
and the second ``reproduce`` worker, read it instead of encoding again.

Without an entry, frames are encoded when a batch first needs them; once a run has encoded
``FILL_SHARE`` of them it will need nearly all (a full run touches every frame several times
over), so it encodes the rest at once and writes the entry. A short run (a notebook's smoke
run, a test) encodes only its own few frames and writes nothing.

An entry is named by a hash of everything its contents depend on: the data fields of the task
config, the simulator config, the numpy and torch versions, and the source of this package's
modules (the standardisers' fitting sample is a constant of :mod:`.task`). A change to any of
them names a new entry, so an entry from older code or other data is never read. Its header
lists each demo's reset seed and length, checked against the demos on load; an entry that does
not match, or cannot be read, is reported and rebuilt. Entries are written atomically (a
temporary file, then a rename): two processes building the same entry both write a whole file,
and either one is correct.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import warnings
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file

from ...checkpoint import save_tensors
from ...memo import latest
from .config import Encoded
from .expert import Demo, make_demos, pose_targets

CACHE_ENV = "UNILDR_CACHE"          # the cache directory; "off" (or "") turns the cache off
CACHE_FORMAT = 1                    # bump when the layout of an entry changes
FILL_SHARE = 1 / 8                  # encoded share of the frames at which a run fills the cache
_SHARED: dict[tuple, TrainingData] = {}      # per data config, see TrainingData.of
_SHARED_KEEP = 2                             # configs kept per process (oldest dropped first)


def cache_dir() -> Path | None:
    """The frame cache's directory, or None when ``UNILDR_CACHE`` is ``off`` or empty."""
    value = os.environ.get(CACHE_ENV)
    if value is None:
        return Path.home() / ".cache" / "unildr_lab"
    if value.strip().lower() in ("", "off", "0", "none"):
        return None
    return Path(value).expanduser()


def _source_digest() -> str:
    """sha256 of this package's module sources (what makes the demos and their frames)."""
    h = hashlib.sha256()
    for path in sorted(Path(__file__).parent.glob("*.py")):
        h.update(path.name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def _entry_name(task, key: tuple) -> str:
    facts = {"format": CACHE_FORMAT, "data": repr(key), "sim": asdict(task.sim_config),
             "numpy": np.__version__, "torch": torch.__version__,
             "python": sys.version_info[:2], "source": _source_digest()}
    return hashlib.sha256(json.dumps(facts, sort_keys=True, default=str).encode()).hexdigest()[:24]


def cache_entry(task) -> Path | None:
    """Where the frame cache keeps ``task``'s training frames (None with the cache off), known
    without making a demo: ``reproduce`` starts one run per cold entry, so that two runs do not
    both encode the same frames."""
    return _entry_path(task, task._data_key)


def _entry_path(task, key: tuple) -> Path | None:
    folder = cache_dir()
    return None if folder is None else folder / "tabletop" / f"{_entry_name(task, key)}.safetensors"


class TrainingData:
    """The demos of one data configuration, their ``(demo, tau0)`` pairs and a memo of their
    encoded frames, imagined hop frames and pose targets.

    ``TrainingData.of(task)`` shares one instance among the tasks of a process with the same
    data (:meth:`.task.Tabletop.for_config`'s copy, the runs one ``reproduce`` worker trains one
    after another), so no frame is encoded twice.
    """

    def __init__(self, task, key: tuple):
        c = task.cfg
        self.key = key
        self.demos: list[Demo] = [d for f in c.families
                                  for d in make_demos(f, c.demos(f), c.demo_seed, task.sim_config,
                                                      c.demo_noise) if d.success]
        self.pairs = np.array([(i, t) for i, d in enumerate(self.demos) for t in range(d.T)],
                              dtype=np.int64)                                        # (P, 2)
        fam = np.array([c.families.index(self.demos[d].family) for d in self.pairs[:, 0]])
        self.by_family = [np.flatnonzero(fam == f) for f in range(len(c.families))]  # rows per family
        self.row_hops = np.array([self.demos[d].scenes[0].hops for d in self.pairs[:, 0]])  # (P,) 0 off relay
        self._rows: dict[tuple[int, int], np.ndarray] = {}
        self.memo: dict[tuple, object] = {}
        self.n_frames = sum(len(d.scenes) for d in self.demos)
        self._encoded_here = 0
        self.source = "encoded"          # "encoded" (here, as needed), "built" (and written) or "cache"
        self._path = _entry_path(task, key)
        if self._path is not None and self._path.exists():
            self._read(self._path)

    @classmethod
    def of(cls, task, key: tuple) -> TrainingData:
        return latest(_SHARED, key, lambda: cls(task, key), _SHARED_KEEP)

    def family_rows(self, f: int, max_hops: int) -> np.ndarray:
        """Rows of ``pairs`` of family ``f`` whose scene asks at most ``max_hops`` look-ups
        (every row of a family without look-ups)."""
        if (f, max_hops) not in self._rows:
            rows = self.by_family[f]
            self._rows[f, max_hops] = rows[self.row_hops[rows] <= max_hops]
        return self._rows[f, max_hops]

    # --- the memo ------------------------------------------------------------------------
    def get(self, d: int, what, make):
        """``make(demo)`` for demo ``d`` and memo key ``what`` (a step t, "hops" or "targets")."""
        key = (d, what)
        if key not in self.memo:
            self.memo[key] = make(self.demos[d])
        return self.memo[key]

    def encoded(self, task, d: int, t: int) -> Encoded:
        if (d, t) not in self.memo:
            self._encoded_here += 1
            if self._path is not None and self._encoded_here >= FILL_SHARE * self.n_frames:
                self.fill(task)
        return self._frame(task, d, t)

    def _frame(self, task, d: int, t: int) -> Encoded:
        return self.get(d, t, lambda demo: task.encode(task.observe(demo.scenes[t], demo.seed)))

    def hops(self, task, d: int) -> list[Encoded]:
        return self.get(d, "hops", task.hop_frames)

    def targets(self, d: int) -> np.ndarray:
        return self.get(d, "targets", pose_targets)

    # --- the frame cache -----------------------------------------------------------------
    def entry_name(self, task) -> str:
        """The cache entry of this data: a hash of everything the frames depend on."""
        return _entry_name(task, self.key)

    def _manifest(self) -> list[list[int]]:
        return [[d.seed, d.T, len(d.scenes)] for d in self.demos]

    def fill(self, task) -> None:
        """Encode every frame not yet in the memo and write the cache entry (once)."""
        path, self._path = self._path, None         # no second fill, whatever happens
        for d, demo in enumerate(self.demos):
            for t in range(len(demo.scenes)):
                self._frame(task, d, t)
            self.hops(task, d)
            self.targets(d)
        if path is None:
            return
        try:
            self._save(path)
            self.source = "built"
        except OSError as err:          # a read-only or full disk: train on, without a cache
            warnings.warn(f"could not write the frame cache entry {path} ({err})", stacklevel=3)

    def _read(self, path: Path) -> None:
        try:
            self._load(path)
            self.source = "cache"
            self._path = None
        except (SafetensorError, OSError, ValueError, KeyError) as err:
            warnings.warn(f"frame cache entry {path} is unusable ({err}); it will be rebuilt",
                          stacklevel=4)
            self.memo.clear()

    def _save(self, path: Path) -> None:
        frames = [self.memo[(d, t)] for d, demo in enumerate(self.demos) for t in range(len(demo.scenes))]
        hops = [e for d in range(len(self.demos)) for e in self.memo[(d, "hops")]]
        out = {m: torch.stack([getattr(e, m) for e in frames]) for m in ("image", "cloud", "state")}
        if hops:
            out.update({f"hop_{m}": torch.stack([getattr(e, m) for e in hops])
                        for m in ("image", "cloud", "state")})
        out["targets"] = torch.from_numpy(np.concatenate([self.memo[(d, "targets")]
                                                          for d in range(len(self.demos))]))
        n_hops = [len(self.memo[(d, "hops")]) for d in range(len(self.demos))]
        meta = {"manifest": json.dumps(self._manifest()), "hops": json.dumps(n_hops),
                "key": repr(self.key)}
        save_tensors(path, out, metadata=meta)

    def _load(self, path: Path) -> None:
        with safe_open(str(path), "pt") as f:
            meta = f.metadata() or {}
        if json.loads(meta.get("manifest", "null")) != self._manifest():
            raise ValueError("its demos (reset seeds, lengths) are not this config's")
        n_hops = json.loads(meta["hops"])
        t = load_file(str(path))
        frame, hop, step = 0, 0, 0
        for d, demo in enumerate(self.demos):
            for s in range(len(demo.scenes)):
                self.memo[(d, s)] = Encoded(t["image"][frame], t["cloud"][frame], t["state"][frame])
                frame += 1
            self.memo[(d, "hops")] = [Encoded(t["hop_image"][j], t["hop_cloud"][j], t["hop_state"][j])
                                      for j in range(hop, hop + n_hops[d])]
            hop += n_hops[d]
            self.memo[(d, "targets")] = t["targets"][step: step + demo.T].numpy()
            step += demo.T
        if frame != len(t["image"]) or step != len(t["targets"]):
            raise ValueError("its frame count is not this config's")


__all__ = ["CACHE_ENV", "TrainingData", "cache_dir", "cache_entry"]
