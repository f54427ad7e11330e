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
holds each demo's :class:`DemoInfo` (reset seed, family, instruction, length, keyframes,
hops): all that training reads of a demo once its frames are encoded. So a run that reads an
entry does not run the expert at all (making the demos is the rest of a run's data time); the
demos themselves are made only if something asks for their scenes (:attr:`TrainingData.demos`),
and then checked against the header. An entry that does not match, or cannot be read, is
reported and rebuilt. Entries are written atomically (a
temporary file, then a rename): two processes building the same entry both write a whole file,
and either one is correct.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import warnings
from dataclasses import asdict, dataclass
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
CACHE_FORMAT = 2                    # bump when the layout of an entry changes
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


@dataclass(frozen=True)
class DemoInfo:
    """What training reads of a :class:`.expert.Demo` besides its encoded frames (a demo's
    fields of the same names; ``n_scenes = len(demo.scenes)``)."""

    family: str
    instruction: str
    seed: int
    T: int
    n_scenes: int
    hops: int
    keyframes: np.ndarray            # (K,) int64
    keyframe_names: tuple[str, ...]

    @classmethod
    def of(cls, demo: Demo) -> DemoInfo:
        return cls(demo.family, demo.instruction, demo.seed, demo.T, len(demo.scenes), demo.hops,
                   demo.keyframes, tuple(demo.keyframe_names))

    def row(self) -> list:
        return [self.family, self.instruction, self.seed, self.T, self.n_scenes, self.hops,
                self.keyframes.tolist(), list(self.keyframe_names)]

    @classmethod
    def from_row(cls, r: list) -> DemoInfo:
        f, instr, seed, T, n, hops, keys, names = r
        return cls(f, instr, int(seed), int(T), int(n), int(hops), np.array(keys, dtype=np.int64),
                   tuple(names))


class TrainingData:
    """The demos of one data configuration (:attr:`info`; :attr:`demos` with their scenes), their
    ``(demo, tau0)`` pairs and a memo of their encoded frames, imagined hop frames and pose
    targets, and of the parts of examples cut from them (:meth:`keeper`).

    ``TrainingData.of(task)`` shares one instance among the tasks of a process with the same
    data (:meth:`.task.Tabletop.for_config`'s copy, the runs one ``reproduce`` worker trains one
    after another), so no frame is encoded twice.
    """

    def __init__(self, task, key: tuple):
        c = self.cfg = task.cfg
        self.key, self.sim_config = key, task.sim_config
        self.memo: dict[tuple, object] = {}
        self._kept: dict[str, dict] = {}          # task config -> kept example parts (keeper)
        self._encoded_here = 0
        self.source = "encoded"          # "encoded" (here, as needed), "built" (and written) or "cache"
        self._demos: list[Demo] | None = None
        self._path = _entry_path(task, key)
        self.info = self._read(self._path) if self._path is not None and self._path.exists() else None
        if self.info is None:
            self.info = [DemoInfo.of(d) for d in self.demos]
        self.pairs = np.array([(i, t) for i, d in enumerate(self.info) for t in range(d.T)],
                              dtype=np.int64)                                        # (P, 2)
        fam = np.array([c.families.index(self.info[d].family) for d in self.pairs[:, 0]])
        self.by_family = [np.flatnonzero(fam == f) for f in range(len(c.families))]  # rows per family
        self.row_hops = np.array([self.info[d].hops for d in self.pairs[:, 0]])      # (P,) 0 off relay
        self._rows: dict[tuple[int, int], np.ndarray] = {}
        self.n_frames = sum(d.n_scenes for d in self.info)

    @property
    def demos(self) -> list[Demo]:
        """The expert demos with their scenes (the successful ones, families in turn), made on
        first use: a run that read its frames from the cache never needs them."""
        if self._demos is None:
            c = self.cfg
            demos = [d for f in c.families
                     for d in make_demos(f, c.demos(f), c.demo_seed, self.sim_config, c.demo_noise)
                     if d.success]
            listed = None if self.info is None else [i.row() for i in self.info]
            if listed is not None and [DemoInfo.of(d).row() for d in demos] != listed:
                raise ValueError("the demos made now are not the ones the frame cache entry lists")
            self._demos = demos
        return self._demos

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

    def keeper(self, scope: str, d: int):
        """``keep(what, make)``: ``make()`` once per demo ``d`` and key ``what`` (a tuple), then
        the same object: the parts of examples cut from demo ``d`` that are functions of the
        demo alone (:meth:`.task.Tabletop.example_from_demo`'s inputs, teacher steps, targets).
        ``scope`` names the task config they are made under: tasks that share this data may
        cut other examples from it (another observation time, action horizon or chain)."""
        memo = latest(self._kept, scope, dict, _SHARED_KEEP)

        def keep(what: tuple, make):
            key = (d, *what)
            if key not in memo:
                memo[key] = make()
            return memo[key]
        return keep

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

    def _read(self, path: Path) -> list[DemoInfo] | None:
        """The demo table of the entry at ``path``, its frames put in the memo; None (and a
        warning) when the entry is unusable."""
        try:
            info = self._load(path)
            self.source = "cache"
            self._path = None
            return info
        except (SafetensorError, OSError, ValueError, KeyError, TypeError) as err:
            warnings.warn(f"frame cache entry {path} is unusable ({err}); it will be rebuilt",
                          stacklevel=4)
            self.memo.clear()
            return None

    def _save(self, path: Path) -> None:
        frames = [self.memo[(d, t)] for d, demo in enumerate(self.info) for t in range(demo.n_scenes)]
        hops = [e for d in range(len(self.info)) for e in self.memo[(d, "hops")]]
        out = {m: torch.stack([getattr(e, m) for e in frames]) for m in ("image", "cloud", "state")}
        if hops:
            out.update({f"hop_{m}": torch.stack([getattr(e, m) for e in hops])
                        for m in ("image", "cloud", "state")})
        out["targets"] = torch.from_numpy(np.concatenate([self.memo[(d, "targets")]
                                                          for d in range(len(self.info))]))
        n_hops = [len(self.memo[(d, "hops")]) for d in range(len(self.info))]
        meta = {"demos": json.dumps([d.row() for d in self.info]), "hops": json.dumps(n_hops),
                "key": repr(self.key)}
        save_tensors(path, out, metadata=meta)

    def _load(self, path: Path) -> list[DemoInfo]:
        with safe_open(str(path), "pt") as f:
            meta = f.metadata() or {}
        info = [DemoInfo.from_row(r) for r in json.loads(meta["demos"])]
        n_hops = json.loads(meta["hops"])
        if meta.get("key") != repr(self.key) or len(n_hops) != len(info):
            raise ValueError("its data (demo table, data fields) is not this config's")
        t = load_file(str(path))
        frame, hop, step = 0, 0, 0
        for d, demo in enumerate(info):
            for s in range(demo.n_scenes):
                self.memo[(d, s)] = Encoded(t["image"][frame], t["cloud"][frame], t["state"][frame])
                frame += 1
            self.memo[(d, "hops")] = [Encoded(t["hop_image"][j], t["hop_cloud"][j], t["hop_state"][j])
                                      for j in range(hop, hop + n_hops[d])]
            hop += n_hops[d]
            self.memo[(d, "targets")] = t["targets"][step: step + demo.T].numpy()
            step += demo.T
        if frame != len(t["image"]) or step != len(t["targets"]) or hop != len(t.get("hop_image", ())):
            raise ValueError("its frame count is not this config's")
        return info


__all__ = ["CACHE_ENV", "DemoInfo", "TrainingData", "cache_dir", "cache_entry"]
