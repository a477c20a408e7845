"""params.yaml: typed, frozen, validated parameters for every stage.

Each section of params.yaml maps to a frozen dataclass.  Unknown keys, wrong
types and out-of-range values raise :class:`ParamsError` naming the key.
``resources`` (worker count, backend) never changes an artefact, so no stage
lists it as a param and changing it never makes a stage stale.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from .errors import ParamsError
from .inputs import load_yaml, short

PLANNERS = ("RRT", "RRTConnect", "RRTstar")
SMOOTH_STEPS = ("reduce_vertices", "partial_shortcut", "rope_shortcut", "collapse_close_vertices",
                "bspline", "simplify_max")
BACKENDS = ("local", "loky", "dask", "ray", "sequential")


def spec(default, *, kind, lo=None, hi=None, choices=None, doc=""):
    """A dataclass field carrying its own validation rule."""
    meta = {"kind": kind, "lo": lo, "hi": hi, "choices": choices, "doc": doc}
    if isinstance(default, list):
        return field(default_factory=lambda: tuple(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class SampleParams:
    n_pairs: int = spec(1100, kind=int, lo=1, hi=10**12, doc="start/goal pairs to draw (paper: 1100)")
    max_redraws: int = spec(100, kind=int, lo=0, doc="redraws of an endpoint inside an obstacle")


@dataclass(frozen=True)
class PlanParams:
    planner: str = spec("RRT", kind=str, choices=PLANNERS)
    restarts: int = spec(8, kind=int, lo=1, hi=1000, doc="independent solves per pair")
    max_checks: int = spec(20000, kind=int, lo=10, doc="deterministic budget: motion checks per solve")
    time_limit: float = spec(10.0, kind=float, lo=0.01, hi=86400.0,
                              doc="wall-clock safety net per solve (s)")
    range: float = spec(0.0, kind=float, lo=0.0, doc="RRT step; 0 lets OMPL choose")
    goal_bias: float = spec(0.05, kind=float, lo=0.0, hi=1.0)
    chunk_size: int = spec(32, kind=int, lo=1, doc="pairs per worker process (fixes the RNG streams)")
    probe_pairs: int = spec(50, kind=int, lo=1, doc="stop if none of the first N pairs solves")
    reuse: str = spec("none", kind=str, choices=("none", "valid"),
                      doc="after an environment edit, keep the previous version's solves that are "
                          "still collision-free and replan the rest (plan and smooth)")
    reuse_gain: float = spec(0.01, kind=float, lo=0.0, hi=1.0,
                             doc="with reuse: also replan a pair when space freed by the edit could "
                                 "shorten its path by more than this share")


@dataclass(frozen=True)
class FilterParams:
    max_std: float = spec(2.0, kind=float, lo=0.0, doc="drop paths whose length is > k std from the mean")


@dataclass(frozen=True)
class SmoothParams:
    steps: tuple = spec(["reduce_vertices", "partial_shortcut", "simplify_max"], kind=list,
                        choices=SMOOTH_STEPS)
    keep: str = spec("shortest", kind=str, choices=("shortest", "first"),
                     doc="which restart to keep per pair")


@dataclass(frozen=True)
class MidpointParams:
    depth: int | str = spec("auto", kind="depth", lo=1, hi=8,
                            doc="hierarchy depth d (2^d - 1 networks), or auto: chosen from the data")
    max_depth: int = spec(6, kind=int, lo=1, hi=8, doc="the deepest hierarchy depth auto may choose")
    oracle_target: float = spec(0.995, kind=float, lo=0.0, hi=1.0,
                                doc="auto: share of paths whose 2^d + 1 points must stay clear")
    clearance: float = spec(0.5, kind=float, lo=0.0, hi=1.0,
                            doc="auto: the clearance they must keep, as a share of the inflation")
    consensus_rounds: int = spec(10, kind=int, lo=0, hi=100,
                                 doc="rounds of route sharing between neighbouring pairs; 0: off")
    neighbours: int = spec(12, kind=int, lo=1, hi=256, doc="pairs whose routes each pair tries")
    alternatives: int = spec(15, kind=int, lo=0, hi=64,
                             doc="other valid routes kept per pair for the experts; 0: off")
    alternative_ratio: float = spec(1.3, kind=float, lo=1.0, hi=10.0,
                                    doc="... at most this many times the pair's own length")
    route_clusters: int = spec(16, kind=int, lo=0, hi=256,
                               doc="... tried from one typical pair of each of N route clusters")


@dataclass(frozen=True)
class TrainParams:
    n_test: int = spec(100, kind=int, lo=1, doc="pairs held out for evaluation")
    val_fraction: float = spec(0.1, kind=float, lo=0.0, hi=0.5)
    hidden_layers: int = spec(4, kind=int, lo=1, hi=16)
    hidden_units: int = spec(30, kind=int, lo=1, hi=4096)
    batch_size: int = spec(50, kind=int, lo=1)
    lr: float = spec(0.006, kind=float, lo=1e-7, hi=1.0)
    max_epochs: int = spec(150, kind=int, lo=1)
    patience: int = spec(0, kind=int, lo=0, doc="stop after N epochs without validation gain; 0: never")
    experts: int = spec(1, kind=int, lo=1, hi=16,
                        doc="K hierarchies trained winner-takes-all; recall returns the shortest "
                            "collision-free of their K paths")
    expert_levels: int = spec(3, kind=int, lo=1, hi=8,
                              doc="levels with a copy per expert (where routes part); deeper "
                                  "levels are shared")
    lr_decay: bool = spec(True, kind=bool, doc="cosine decay of the learning rate to max_epochs")
    reuse: str = spec("none", kind=str, choices=("none", "warm"),
                      doc="warm: start from the previous model's weights (and gate) when it has "
                          "the same shape, and train a short schedule from there")
    warm_epochs: int = spec(30, kind=int, lo=1,
                            doc="with reuse warm: the epochs of that schedule (the learning rate "
                                "decays from warm_lr to 0 over them, with lr_decay)")
    warm_patience: int = spec(10, kind=int, lo=1, doc="with reuse warm: epochs without gain before stopping")
    warm_lr: float = spec(0.002, kind=float, lo=1e-7, hi=1.0,
                          doc="with reuse warm: the first learning rate (below lr: Adam's first "
                              "steps at the full rate throw a trained model off its optimum)")
    fit_target: float = spec(0.99, kind=float, lo=0.0, hi=1.0,
                             doc="the share of training pairs that recall must answer with a "
                                 "collision-free path from the networks; below it they underfit")
    fit_rounds: int = spec(0, kind=int, lo=0, hi=10,
                           doc="below fit_target after the schedule: up to N more schedules of "
                               "max_epochs from the weights reached, at half the rate, while the "
                               "share rises; 0: never (the paper)")


@dataclass(frozen=True)
class EvaluateParams:
    planner: str = spec("RRT", kind=str, choices=PLANNERS)
    max_checks: int = spec(20000, kind=int, lo=10)
    time_limit: float = spec(10.0, kind=float, lo=0.01, hi=86400.0)
    recall_repeats: int = spec(200, kind=int, lo=1, doc="timing repeats of the batched recall")
    plot_paths: int = spec(20, kind=int, lo=0, doc="test paths drawn in the path plot")
    extra_queries: int = spec(0, kind=int, lo=0, hi=1_000_000,
                              doc="fresh query pairs drawn from the regions, beside the test pairs")


@dataclass(frozen=True)
class RunParams:
    """What `pipeline run all` does beyond running the stale stages; no stage lists it, so
    changing it never makes a stage stale."""

    max_pairs: int = spec(0, kind=int, lo=0, hi=10**12,
                          doc="where the trained networks stay below train.fit_target, double "
                              "sample.n_pairs in params.yaml, up to this, and run again; 0: "
                              "never (the paper)")
    max_hidden_units: int = spec(0, kind=int, lo=0, hi=4096,
                                 doc="where they still do with sample.n_pairs at max_pairs, double "
                                     "train.hidden_units in params.yaml, up to this, and train "
                                     "again; 0: never (the paper)")


@dataclass(frozen=True)
class Resources:
    n_jobs: int = spec(2, kind=int, lo=-1, hi=4096, doc="worker processes; -1: all cores")
    backend: str = spec("local", kind=str, choices=BACKENDS)
    address: str = spec("", kind=str, doc="scheduler address for the dask backend")

    @property
    def workers(self) -> int:
        """Worker processes (or threads) to use: ``n_jobs``, -1 meaning one per core."""
        return (os.cpu_count() or 1) if self.n_jobs == -1 else max(1, self.n_jobs)


SECTIONS: dict[str, type] = {
    "sample": SampleParams,
    "plan": PlanParams,
    "filter": FilterParams,
    "smooth": SmoothParams,
    "midpoints": MidpointParams,
    "train": TrainParams,
    "evaluate": EvaluateParams,
    "run": RunParams,
    "resources": Resources,
}


@dataclass(frozen=True)
class Params:
    env: str
    seed: int
    sample: SampleParams
    plan: PlanParams
    filter: FilterParams
    smooth: SmoothParams
    midpoints: MidpointParams
    train: TrainParams
    evaluate: EvaluateParams
    run: RunParams
    resources: Resources
    raw: dict = field(default_factory=dict, compare=False, repr=False)

    def section_dict(self, name: str) -> dict:
        return to_plain(getattr(self, name))


def to_plain(obj) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, tuple):
        return [to_plain(v) for v in obj]
    return obj


# Bounds for values whose field names none: they keep every product of params (timeouts,
# array sizes) finite and inside int64.
DEFAULT_HI = {int: 10**9, float: 1e9}


def _check_value(where: str, value, meta) -> Any:
    kind = meta["kind"]
    if kind == "depth":  # an integer, or the word auto
        if value == "auto":
            return value
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParamsError(f"{where}: expected an integer or 'auto', got {value!r}")
        kind = int
    if kind is bool:
        if not isinstance(value, bool):
            raise ParamsError(f"{where}: expected true or false, got {short(value)}")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParamsError(f"{where}: expected an integer, got {short(value)}")
    elif kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParamsError(f"{where}: expected a number, got {short(value)}")
        value = float(value)
        if not math.isfinite(value):
            raise ParamsError(f"{where}: expected a finite number, got {short(value)}")
    elif kind is str:
        if not isinstance(value, str):
            raise ParamsError(f"{where}: expected a string, got {short(value)}")
    elif kind is list:
        if not isinstance(value, list) or not value:
            raise ParamsError(f"{where}: expected a non-empty list, got {short(value)}")
        for v in value:
            if meta["choices"] and v not in meta["choices"]:
                raise ParamsError(f"{where}: unknown entry {short(v)}; choose from {list(meta['choices'])}")
        return tuple(value)
    if meta["choices"] and value not in meta["choices"]:
        raise ParamsError(f"{where}: unknown value {short(value)}; choose from {list(meta['choices'])}")
    if meta["lo"] is not None and value < meta["lo"]:
        raise ParamsError(f"{where}: must be >= {meta['lo']}, got {short(value)}")
    hi = meta["hi"] if meta["hi"] is not None else DEFAULT_HI.get(kind)
    if hi is not None and value > hi:
        raise ParamsError(f"{where}: must be <= {hi}, got {short(value)}")
    return value


def build_section(name: str, raw, source: str = "params.yaml"):
    cls = SECTIONS[name]
    raw = {} if raw is None else raw
    if not isinstance(raw, dict):
        raise ParamsError(f"{source}: key '{name}': expected a mapping, got {short(raw)}")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(raw) - set(known))
    if unknown:
        raise ParamsError(f"{source}: key '{name}.{unknown[0]}': unknown parameter; "
                          f"known: {sorted(known)}")
    values = {k: _check_value(f"{source}: key '{name}.{k}'", v, known[k].metadata)
              for k, v in raw.items()}
    return cls(**values)


def parse_params(doc, source: str = "params.yaml") -> Params:
    if not isinstance(doc, dict):
        raise ParamsError(f"{source}: expected a YAML mapping at the top level")
    allowed = {"env", "seed", *SECTIONS}
    unknown = sorted(set(doc) - allowed)
    if unknown:
        raise ParamsError(f"{source}: key '{unknown[0]}': unknown section; known: {sorted(allowed)}")
    env = doc.get("env")
    if not isinstance(env, str) or not env:
        raise ParamsError(f"{source}: key 'env': expected the path of an environment file, "
                          f"e.g. data/envs/paper2d.yaml, got {short(env)}")
    seed = doc.get("seed", 1)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 < seed < 2**31:
        raise ParamsError(f"{source}: key 'seed': expected an integer in 1..2^31-1, got {short(seed)}")
    sections = {name: build_section(name, doc.get(name), source) for name in SECTIONS}
    return Params(env=env, seed=seed, raw=doc, **sections)


def available_memory() -> int:
    """Bytes this machine can still give (MemAvailable), or 0 where /proc does not say."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0


def check_sizes(params: Params, dimension: int, source: str = "params.yaml") -> None:
    """Refuse, before any stage starts, a dataset that cannot fit in memory.

    The largest per-pair footprint is training's: every network's two inputs and
    target per pair, as float64 and float32 copies, plus the endpoints.
    """
    n = params.sample.n_pairs
    depth = params.midpoints.depth
    depth = params.midpoints.max_depth if depth == "auto" else depth  # auto: at most max_depth
    networks = (2 ** depth - 1) * params.train.experts
    per_pair = 8 * dimension * (2 + 3 * networks) * 3
    need, have = n * per_pair, available_memory()
    if have and need > have:
        raise ParamsError(f"{source}: key 'sample.n_pairs': {n} pairs in dimension {dimension} need "
                          f"about {need / 2**30:.1f} GiB of memory to train on, but "
                          f"{have / 2**30:.1f} GiB are available; lower sample.n_pairs to at most "
                          f"{have // per_pair}")


def load_params(path="params.yaml") -> Params:
    p = Path(path)
    if not p.is_file():
        raise ParamsError(f"{p}: not found; run from the project root, where params.yaml lives")
    return parse_params(load_yaml(p, lambda problem: ParamsError(f"{p}: {problem}")), str(p))
