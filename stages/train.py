"""Stage `train`: one MLP per node of the midpoint hierarchy, trained together as one
batched model (`models/lmln/`)."""

from __future__ import annotations

from pathlib import Path

from pipeline import artifacts as art
from pipeline import paths
from pipeline.env import load_env
from pipeline.errors import ParamsError
from pipeline.hashing import md5_file
from pipeline.nets import TrainConfig, train_batched
from pipeline.params import Params
from pipeline.progress import say
from pipeline.seeds import derive_seed
from pipeline.stage_main import stage_main
from pipeline.training import (MidpointData, normalise, normalise_inputs, offset_targets,
                               route_clusters, save_model, split_pairs)


def run_train(params: Params, root: Path = Path(".")) -> dict:
    env = load_env(root / params.env)
    table, meta = art.read_table(root / paths.MIDPOINTS, "midpoints", env)
    depth = int(meta["extra"]["depth"])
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
    yo, scale = offset_targets(xn, normalise(data.y, env), tr)
    cfg = TrainConfig(hidden_layers=tp.hidden_layers, hidden_units=tp.hidden_units,
                      batch_size=tp.batch_size, lr=tp.lr, max_epochs=tp.max_epochs,
                      patience=tp.patience, lr_decay=tp.lr_decay,
                      seed=derive_seed(params.seed, "train"), experts=tp.experts,
                      expert_nodes=2**min(tp.expert_levels, depth) - 1)
    init = route_clusters(xn[:, tr], yo[:, tr], tp.experts, derive_seed(params.seed, "experts"))
    model, curves, info = train_batched(xn[:, tr], yo[:, tr], xn[:, va], yo[:, va], cfg, init)
    save_model(root / paths.MODEL_DIR, model, curves, info, env, depth, params, scale,
               dataset_md5=md5_file(root / paths.MIDPOINTS),
               split={"n_train": len(train_ids), "n_val": len(val_ids), "n_test": len(test_ids),
                      "test_pair_ids": test_ids.tolist()})
    art.write_json(root / paths.TRAIN_TIMING, {
        "train_seconds": info["train_seconds"], "epochs_run": info["epochs_run"],
        "steps": info["steps"], "networks": data.k, "train_pairs": len(train_ids),
        "note": "wall-clock time varies run to run; it is kept out of the model card"})
    final_val = ([curves["val"][e - 1][j] for j, e in enumerate(info["best_epochs"])]
                 if curves["val"] else None)
    experts = (f" x {tp.experts} experts (pairs won: {info['expert_pairs']})" if tp.experts > 1
               else "")
    say(f"train: {data.k} networks{experts} on {len(train_ids)} pairs ({len(val_ids)} validation, "
        f"{len(test_ids)} held out), {info['epochs_run']} epochs in {info['train_seconds']:.2f} s; "
        f"best validation epochs {info['best_epochs']}")
    return {**info, "final_val": final_val}


if __name__ == "__main__":
    stage_main("train", run_train)
