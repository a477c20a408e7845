"""Stage `train`: one MLP per node of the midpoint hierarchy, trained together as one
batched model (`models/lmln/`)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from pipeline import artifacts as art
from pipeline import paths, reuse
from pipeline.env import load_env
from pipeline.errors import ParamsError
from pipeline.hashing import md5_file
from pipeline.nets import TrainConfig, assign_pairs, network_layout, train_batched
from pipeline.params import Params
from pipeline.progress import say
from pipeline.seeds import derive_seed
from pipeline.stage_main import stage_main
from pipeline.training import (GATE_LAYERS, GATE_UNITS, CurvesPlot, MidpointData, constant_nodes,
                               depth_limit, first_routes, normalise, normalise_inputs, offset_targets,
                               route_clusters, route_tables, save_model, split_pairs, val_at_best)


def bare_model(model, cfg, env, depth, scale):
    """The trained networks as a recall :class:`~pipeline.recall.Model` without a gate."""
    import json as _json

    from pipeline.recall import Model

    node, _ = network_layout(2**depth - 1, cfg.experts, cfg.expert_nodes)
    return Model(depth=depth, dim=env.dimension, low=np.asarray(env.bounds.low, float),
                 high=np.asarray(env.bounds.high, float), layers=model.numpy_layers(), card={},
                 env_json=_json.dumps(env.to_json()), experts=cfg.experts,
                 expert_nodes=cfg.expert_nodes, out_scale=np.asarray(scale, np.float32)[node])


def recalled_free(model, cfg, env, depth, scale, starts, goals):
    """Each expert's *recalled* path (the full hierarchy, not teacher-forced) for these
    pairs, checked exactly against the real obstacles: (free (n, K), length (n, K))."""
    bare = bare_model(model, cfg, env, depth, scale)
    cand = bare.candidates(starts, goals)  # (n, K, 2^d + 1, dim)
    n, k = cand.shape[:2]
    flat = cand.reshape(n * k, *cand.shape[2:]).astype(np.float64)
    free = bare.obstacles.paths_free(flat).reshape(n, k)
    length = np.linalg.norm(np.diff(flat, axis=1), axis=2).sum(axis=1).reshape(n, k)
    return free, length


def gate_labels(model, cfg, env, depth, scale, xn, yo, rows, starts, goals):
    """Per pair: the expert whose *recalled* path (not teacher-forced) is the shortest of
    the experts' exactly collision-free paths, which is what recall should try first;
    where none is free, the expert that fits the pair's own route best."""
    labels = assign_pairs(model, xn[:, rows], yo[:, rows], cfg)
    if not len(rows):
        return labels
    free, length = recalled_free(model, cfg, env, depth, scale, starts[rows], goals[rows])
    best = np.where(free, length, np.inf).argmin(axis=1)
    return np.where(free.any(axis=1), best, labels)


def train_gate(model, xn, yo, tr, va, cfg, env=None, depth=None, scale=None, starts=None,
               goals=None, init_flat=None):
    """A small classifier from (start, goal) to the expert recall should try first (the one
    whose recalled path is the shortest clear one, :func:`gate_labels`): (BatchedMLP of one
    network, {"train": acc, "val": acc}).  ``init_flat``: a warm start's previous gate."""
    k = cfg.experts
    if env is None:
        labels = [assign_pairs(model, xn[:, rows], yo[:, rows], cfg) for rows in (tr, va)]
    else:
        labels = [gate_labels(model, cfg, env, depth, scale, xn, yo, rows, starts, goals)
                  for rows in (tr, va)]
    onehot = [np.eye(k, dtype=np.float32)[lab][None] for lab in labels]
    gcfg = TrainConfig(hidden_layers=GATE_LAYERS, hidden_units=GATE_UNITS,
                       batch_size=cfg.batch_size, lr=cfg.lr, max_epochs=cfg.max_epochs,
                       patience=cfg.patience, lr_decay=cfg.lr_decay, seed=cfg.seed + 1)
    gate, _curves, _info = train_batched(xn[:1, tr], onehot[0], xn[:1, va], onehot[1], gcfg,
                                         init_flat=init_flat)
    acc = {}
    for name, rows, lab in (("train", tr, labels[0]), ("val", va, labels[1])):
        if len(rows):
            acc[name] = float((gate.forward_np(xn[:1, rows])[0].argmax(1) == lab).mean())
    return gate, acc


def underfit_note(clear: dict, target: float, n_pairs: int, max_pairs: int, units: int = 0,
                  max_units: int = 0, limit: str | None = None) -> str | None:
    """The train stage's warning where the networks do not fit their own training pairs
    (a share below ``target``, train.fit_target): a layout whose recall will need repair
    more often, and what raises it (README: Layouts of other kinds, measured): more pairs,
    which `pipeline run all` draws itself while n_pairs is below run.max_pairs, then wider
    networks, which it makes itself while hidden_units is below run.max_hidden_units."""
    share = clear.get("train")
    if share is None or share >= target:
        return None
    val = f", {clear['val'] * 100:.1f}% of the validation pairs" if "val" in clear else ""
    if limit:  # (pipeline.training.depth_limit) the points per path, not the networks
        return (f"train: warning: recall answers only {share * 100:.1f}% of the training pairs"
                f"{val} with a collision-free path: {limit}")
    if max_pairs > n_pairs:
        more = (f"more pairs raise it: `pipeline run all` doubles sample.n_pairs, up to "
                f"run.max_pairs ({max_pairs})")
    elif max_units > units:
        more = (f"wider networks may raise it: sample.n_pairs ({n_pairs}) grows no further "
                f"(run.max_pairs {max_pairs}), so `pipeline run all` doubles train.hidden_units, "
                f"up to run.max_hidden_units ({max_units})")
    else:
        more = (f"more pairs or wider networks may raise it: raise sample.n_pairs ({n_pairs}) "
                f"or train.hidden_units ({units}) yourself, or run.max_pairs or "
                f"run.max_hidden_units above them for `pipeline run all` to")
    return (f"train: warning: recall answers only {share * 100:.1f}% of the training pairs{val} "
            f"with a collision-free path: the networks underfit this layout (wide start and goal "
            f"regions need more data); {more}; see the README's 'Layouts of other kinds'")


def clear_share(model, cfg, env, depth, scale, starts, goals) -> float:
    """The share of these pairs that recall answers with an exactly collision-free path from
    the networks alone (an expert's, or a mix of the experts' top levels: Model.plan's
    verified answers; its gate decides only the order of the tries).  Without stitching:
    this measures how well the networks fit their pairs, and a stitched answer would hide
    an underfit that the fit rounds and the growth are there to cure."""
    if not len(starts):
        return float("nan")
    bare = bare_model(model, cfg, env, depth, scale)
    return float(bare.plan(starts, goals, adaptive=False, stitch=False)[1].mean())


def fit_further(model, curves, info, share, tp, cfg, env, depth, scale, starts, goals, tr,
                arrays, routes, val_routes, threads):
    """Where recall from the trained networks answers fewer than ``tp.fit_target`` of their
    own training pairs with a clear path (:func:`clear_share`; they underfit: wide start and goal regions), train up to
    ``tp.fit_rounds`` more schedules of ``max_epochs`` from the weights reached, the rate
    decaying from half of ``lr``, while the share rises; a round that does not raise it is
    dropped.  Each network keeps its best validation epoch across the rounds (the round's
    start is its epoch 0).  ``share``: the trained networks' :func:`clear_share` of the
    training pairs.  Returns (model, curves, info, share), the curves and epochs continued
    and the share of the model returned; ``info["fit_rounds"]`` says what each round did."""
    if not tp.fit_rounds:
        return model, curves, info, share
    rounds = []
    more = dataclasses.replace(cfg, lr=cfg.lr / 2, patience=0, patience_on_mean=False)
    while len(rounds) < tp.fit_rounds and share < tp.fit_target:
        say(f"train: recall answers {share * 100:.1f}% of the training pairs with a clear path "
            f"(train.fit_target {tp.fit_target * 100:g}%): {cfg.max_epochs} more epochs "
            f"from the weights reached, from lr {more.lr:g} (round {len(rounds) + 1} of "
            f"{tp.fit_rounds})")
        m2, c2, i2 = train_batched(*arrays, more, init_flat=model.flat.numpy().copy(),
                                   routes=routes, val_routes=val_routes, threads=threads)
        after = clear_share(m2, cfg, env, depth, scale, starts[tr], goals[tr])
        rounds.append({"epochs": i2["epochs_run"], "lr": more.lr, "clear_share_before": share,
                       "clear_share_after": after, "kept": after > share})
        info["train_seconds"] += i2["train_seconds"]  # spent either way
        if after <= share:
            break
        model, share = m2, after
        n1 = len(curves["epoch"])
        curves = {"epoch": curves["epoch"] + [n1 + e for e in c2["epoch"]],
                  "train": curves["train"] + c2["train"], "val": curves["val"] + c2["val"]}
        info = {**info, "epochs_run": info["epochs_run"] + i2["epochs_run"],
                "steps": info["steps"] + i2["steps"], "expert_pairs": i2["expert_pairs"],
                "best_epochs": [b1 if b2 == 0 else n1 + b2
                                for b1, b2 in zip(info["best_epochs"], i2["best_epochs"])]}
        info["best_epoch"] = max(info["best_epochs"])
    if rounds:
        say(f"train: after {len(rounds)} more round(s): {share * 100:.1f}% of the training pairs "
            f"answered clear")
    info["fit_rounds"] = rounds
    return model, curves, info, share


@dataclasses.dataclass
class TrainInputs:
    """What the train stage trains on (:func:`train_inputs`): the pairs' split, the
    normalised inputs and offset targets of every network, the schedule, the experts'
    initial routes and the pairs' other valid routes (also bench/warm_schedules.py's)."""

    data: MidpointData
    train_ids: np.ndarray
    val_ids: np.ndarray
    test_ids: np.ndarray
    tr: np.ndarray  # the rows of the training and validation pairs
    va: np.ndarray
    xn: np.ndarray  # (M, N, 2 dim) normalised inputs
    yo: np.ndarray  # (M, N, dim) offset targets, in units of scale
    scale: np.ndarray
    cfg: TrainConfig
    init: np.ndarray
    routes: tuple | None
    val_routes: tuple | None
    route_pairs: int  # pairs with another valid route

    @property
    def arrays(self):
        """train_batched's (x_train, y_train, x_val, y_val)."""
        return (self.xn[:, self.tr], self.yo[:, self.tr], self.xn[:, self.va], self.yo[:, self.va])


def train_inputs(params: Params, env, table, depth: int) -> TrainInputs:
    """The train stage's inputs from the midpoints table (of this depth) and params."""
    tp = params.train
    data = MidpointData(table, env.dimension)
    n_pairs = len(data.pair_ids)
    if tp.n_test >= n_pairs:
        raise ParamsError(f"params.yaml: key 'train.n_test': {tp.n_test} test pairs leave none to "
                          f"train on ({n_pairs} pairs in {paths.MIDPOINTS}); lower it or raise "
                          f"sample.n_pairs")
    train_ids, val_ids, test_ids = split_pairs(data.pair_ids, tp.n_test, tp.val_fraction, params.seed)
    if tp.batch_size > len(train_ids):
        raise ParamsError(f"params.yaml: key 'train.batch_size': {tp.batch_size} is larger than the "
                          f"{len(train_ids)} training pairs; lower it")
    xn = normalise_inputs(data.x, env)
    tr, va = data.rows(train_ids), data.rows(val_ids)
    yn = normalise(data.y, env)
    yo, scale = offset_targets(xn, yn, tr)
    cfg = TrainConfig(hidden_layers=tp.hidden_layers, hidden_units=tp.hidden_units,
                      batch_size=tp.batch_size, lr=tp.lr, max_epochs=tp.max_epochs,
                      patience=tp.patience, lr_decay=tp.lr_decay,
                      seed=derive_seed(params.seed, "train"), experts=tp.experts,
                      expert_nodes=2**min(tp.expert_levels, depth) - 1,
                      constant=constant_nodes(xn, yn, tr))
    routes = val_routes = None
    # pairs with another valid route: with any, the experts learn every pair on its nearest
    route_pairs = int(data.alt_valid.any(axis=0).sum())  # (0, n) without any: 0
    init = route_clusters(xn[:, tr], yo[:, tr], tp.experts, derive_seed(params.seed, "experts"))
    if tp.experts > 1 and data.alt_x.shape[0]:  # the pairs' other valid routes, for the experts
        xr, yr, vr = route_tables(data, env, scale)
        pick = first_routes(yr, vr, init, tr, tp.experts)  # a warm start re-picks from its model
        routes = (xr[:, :, tr], yr[:, :, tr], vr[:, tr], pick[:, tr])
        val_routes = (xr[:, :, va], yr[:, :, va], vr[:, va])
    return TrainInputs(data, train_ids, val_ids, test_ids, tr, va, xn, yo, scale, cfg, init,
                       routes, val_routes, route_pairs)


def run_train(params: Params, root: Path = Path(".")) -> dict:
    env = load_env(root / params.env)
    table, meta = art.read_table(root / paths.MIDPOINTS, "midpoints", env)
    depth = int(meta["extra"]["depth"])
    tp = params.train
    inp = train_inputs(params, env, table, depth)
    data, xn, yo, scale, tr, va, cfg = inp.data, inp.xn, inp.yo, inp.scale, inp.tr, inp.va, inp.cfg
    train_ids, val_ids, test_ids = inp.train_ids, inp.val_ids, inp.test_ids
    routes, val_routes, route_pairs = inp.routes, inp.val_routes, inp.route_pairs
    n_pairs = len(data.pair_ids)
    threads = params.resources.workers  # the experts and the shared networks side by side
    warm = None
    if tp.reuse == "warm" and not reuse.forced():
        warm = previous_weights(root, cfg, data.k, xn.shape[2], yo.shape[2])
    warm_cfg = dataclasses.replace(cfg, patience=tp.warm_patience, patience_on_mean=True,
                                   lr=tp.warm_lr, max_epochs=tp.warm_epochs)
    arrays = inp.arrays  # built once: the training and fit_further's rounds share them
    if warm is None:
        model, curves, info = train_batched(*arrays, cfg, inp.init, routes=routes,
                                            val_routes=val_routes, threads=threads)
    else:  # a short schedule from the previous weights: warm_lr decaying over warm_epochs
        flat, warm_md5 = warm[:2]
        model, curves, info = train_batched(*arrays, warm_cfg, init_flat=flat, routes=routes,
                                            val_routes=val_routes, threads=threads)
        info["warm_start"] = {"derived_from": {"path": paths.MODEL_DIR, "md5": warm_md5},
                              "epochs": tp.warm_epochs, "patience": tp.warm_patience,
                              "lr": tp.warm_lr,
                              # pairs with another valid route, the previous model's and now
                              "route_pairs": {"previous": warm[3], "now": route_pairs}}
    starts, goals = data.x[0, :, :env.dimension], data.x[0, :, env.dimension:]
    train_share = clear_share(model, cfg, env, depth, scale, starts[tr], goals[tr])
    model, curves, info, train_share = fit_further(
        model, curves, info, train_share, tp, cfg, env, depth, scale, starts, goals, tr,
        arrays, routes, val_routes, threads)
    plot = None
    try:
        plot = CurvesPlot(curves, model.k, info.get("constant_networks", ()))  # beside the gate's training
        gate = None
        if tp.experts > 1:  # the gate warm-starts too where the previous model has one of its shape
            dim = env.dimension
            gate_flat = warm[2] if warm is not None else None
            gate = train_gate(model, xn, yo, tr, va, cfg if gate_flat is None else warm_cfg, env,
                              depth, scale, data.x[0, :, :dim], data.x[0, :, dim:],
                              init_flat=gate_flat)
            if warm is not None:
                info["warm_start"]["gate"] = "warm" if gate_flat is not None else "cold"
            info["gate_accuracy"] = gate[1]
        info["clear_share"] = {"train": train_share} if len(tr) else {}
        info["route_pairs"] = route_pairs
        if len(va):  # the training pairs' share is fit_further's, of this very model
            info["clear_share"]["val"] = clear_share(model, cfg, env, depth, scale, starts[va],
                                                     goals[va])
        with art.atomic_dir(root / paths.MODEL_DIR) as model_dir:  # the whole folder, or nothing
            save_model(model_dir, model, curves, info, env, depth, params, scale,
                       dataset_md5=md5_file(root / paths.MIDPOINTS),
                       split={"n_train": len(train_ids), "n_val": len(val_ids), "n_test": len(test_ids),
                              "test_pair_ids": test_ids.tolist()}, gate=gate[0] if gate else None,
                       curves_png=plot)
    finally:
        if plot is not None:
            plot.close()
    art.write_json(root / paths.TRAIN_TIMING, {
        "train_seconds": info["train_seconds"], "epochs_run": info["epochs_run"],
        "steps": info["steps"], "networks": data.k, "train_pairs": len(train_ids),
        "warm_start": info.get("warm_start"), "fit_rounds": info.get("fit_rounds"),
        "note": "wall-clock time varies run to run; it is kept out of the model card"})
    final_val = ([val_at_best(curves, info, j, e) for j, e in enumerate(info["best_epochs"])]
                 if curves["val"] else None)
    experts = (f" x {tp.experts} experts (pairs won: {info['expert_pairs']})" if tp.experts > 1
               else "")
    if warm is not None:
        say(f"train: warm start from the previous model ({warm[1][:8]}): {tp.warm_epochs} epochs "
            f"from lr {tp.warm_lr:g}, or fewer after {tp.warm_patience} without validation gain")
        switched = route_switch_note(warm[3], route_pairs, n_pairs)
        if switched:
            say(switched)
    say(f"train: {data.k} network{'s' if data.k != 1 else ''}{experts} on {len(train_ids)} pairs ({len(val_ids)} validation, "
        f"{len(test_ids)} held out), {info['epochs_run']} epochs in {info['train_seconds']:.2f} s; "
        f"best validation epochs {info['best_epochs']}")
    share = info["clear_share"].get("train")
    note = underfit_note(info["clear_share"], tp.fit_target, params.sample.n_pairs,
                         params.run.max_pairs, tp.hidden_units, params.run.max_hidden_units,
                         depth_limit(root, share, tp.fit_target) if share is not None else None)
    if note:
        say(note)
    return {**info, "final_val": final_val}



def previous_weights(root: Path, cfg: TrainConfig, m: int, n_in: int, n_out: int):
    """The previous model's parameters as one flat vector, when its networks have exactly
    the shapes this training builds; else None (then: a cold start)."""
    from safetensors.numpy import load as st_load

    prev = reuse.previous_version(root, "train", paths.MODEL_DIR)
    if prev is None:
        say("train: reuse: no previous model in the cache; training from scratch")
        return None
    try:
        manifest = json.loads(prev[0].read_text())
        weights = st_load(_cached_file(prev[0], manifest, Path(paths.MODEL_WEIGHTS).name))
    except (OSError, ValueError, KeyError, StopIteration):
        say("train: reuse: the previous model is not readable from the cache; training from scratch")
        return None
    node, _ = network_layout(m, cfg.experts, min(m, cfg.expert_nodes or m))
    flat = _flat_weights(weights, "layers", [n_in] + [cfg.hidden_units] * cfg.hidden_layers
                         + [n_out], len(node))
    if flat is None:
        say("train: reuse: the previous model has another shape; training from scratch")
        return None
    gate = (_flat_weights(weights, "gate", [n_in] + [GATE_UNITS] * GATE_LAYERS + [cfg.experts], 1)
            if cfg.experts > 1 else None)
    return flat, prev[1], gate, _previous_route_pairs(prev[0], manifest)


def _cached_file(manifest_path: Path, manifest: list, name: str) -> bytes:
    """The bytes of file ``name`` of a cached directory version (its manifest, as
    :func:`reuse.previous_version` returns it, and the manifest's entries)."""
    entry = next(e for e in manifest if e["relpath"] == name)
    return (manifest_path.parent.parent / entry["md5"][:2] / entry["md5"][2:]).read_bytes()


def _previous_route_pairs(manifest_path: Path, manifest: list):
    """The previous model card's count of pairs with another valid route, or None (a card
    from before the count was kept, or one not readable)."""
    try:
        card = json.loads(_cached_file(manifest_path, manifest, "card.json"))
        value = card["training"].get("route_pairs")
    except (OSError, ValueError, KeyError, StopIteration, AttributeError):
        return None
    return value if isinstance(value, int) else None


def route_switch_note(previous: int | None, now: int, n_pairs: int) -> str | None:
    """The train stage's note where a warm start's dataset switched how the experts train:
    without other valid routes they are trained winner-takes-all (each expert on the pairs
    it wins), with them every expert learns every pair on its nearest valid route.  Then
    the previous experts start far from where this training ends, and a warm start falls
    short of a cold start's validation loss (bench/obstacle_edit.py's "moved" edit: 0 ->
    4,914 of 10,000 pairs, 30 warm epochs ending 4% above the cold start, which they
    matched at its epoch 68).  None where nothing switched or the previous count is
    unknown."""
    if previous is None or (previous == 0) == (now == 0):
        return None
    how = ("every expert now learns every pair, on its nearest valid route" if now
           else "the experts are now trained winner-takes-all, each on the pairs it wins")
    return (f"train: note: {now} of {n_pairs} pairs have another valid route, against "
            f"{previous} in the previous model's dataset, so {how}; the warm start begins far "
            f"from where that training ends and may end above a cold start's validation loss "
            f"(`pipeline run train --force` trains from scratch)")


def _flat_weights(weights: dict, prefix: str, sizes: list, k: int):
    """The ``prefix.i.weight`` / ``prefix.i.bias`` tensors of K networks of these layer sizes
    as one flat vector (BatchedMLP's parameter order); None where any is missing, has
    another shape, or there are more layers."""
    parts = []
    for i, (a, b) in enumerate(zip(sizes, sizes[1:])):
        w, bias = weights.get(f"{prefix}.{i}.weight"), weights.get(f"{prefix}.{i}.bias")
        if w is None or bias is None or w.shape != (k, a, b) or bias.shape != (k, b):
            return None
        parts += [w.ravel(), bias.ravel()]
    return None if f"{prefix}.{len(sizes) - 1}.weight" in weights else np.concatenate(parts)

if __name__ == "__main__":
    stage_main("train", run_train)
