"""Training time and test midpoint error: our batched trainer against plain torch.

    python bench/train_speed.py [--depth 2] [--epochs 300] [--threads N]

Needs the smoothed dataset of the active environment (`make run` first).  Both
trainers get the same pairs, split, normalisation and architecture (the
paper's 4 x 30 ReLU MLPs, Adam, MSE, batch 50):

* plain: one torch.nn.Sequential per network, autograd, torch.optim.Adam
  (lr 1e-3), trained one after the other for --epochs epochs;
* ours: pipeline.nets.train_batched with params.yaml's train section: all
  networks as one batched model, hand-written backprop, best validation epoch.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pipeline import artifacts as art, paths  # noqa: E402
from pipeline.dataset import midpoint_table  # noqa: E402
from pipeline.env import load_env  # noqa: E402
from pipeline.nets import TrainConfig, forward_numpy, train_batched  # noqa: E402
from pipeline.params import load_params  # noqa: E402
from pipeline.training import MidpointData, normalise, normalise_inputs, split_pairs  # noqa: E402


def plain_torch(x_tr, y_tr, epochs, batch, lr, seed):
    torch.manual_seed(seed)
    torch.set_num_threads(1)
    nets = []
    t0 = time.perf_counter()
    for k in range(len(x_tr)):
        layers, a = [], x_tr.shape[2]
        for _ in range(4):
            layers += [torch.nn.Linear(a, 30), torch.nn.ReLU()]
            a = 30
        net = torch.nn.Sequential(*layers, torch.nn.Linear(a, y_tr.shape[2]))
        opt = torch.optim.Adam(net.parameters(), lr=lr)
        xt = torch.as_tensor(x_tr[k], dtype=torch.float32)
        yt = torch.as_tensor(y_tr[k], dtype=torch.float32)
        n = len(xt)
        for _ in range(epochs):
            perm = torch.randperm(n)
            for s in range(0, n, batch):
                idx = perm[s:s + batch]
                loss = torch.nn.functional.mse_loss(net(xt[idx]), yt[idx])
                opt.zero_grad()
                loss.backward()
                opt.step()
        nets.append(net)
    return nets, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--depth", type=int, default=2)
    ap.add_argument("--epochs", type=int, default=300)
    ap.add_argument("--threads", type=int, default=0,
                    help="training threads (default: resources.n_jobs, as the train stage)")
    args = ap.parse_args()
    params = load_params()
    env = load_env(params.env)
    smooth, _ = art.read_table(paths.PATHS_SMOOTH, "smooth_paths", env)
    table = midpoint_table(smooth.column("pair_id").to_numpy(), art.column_paths(smooth, "states"),
                           args.depth, env.dimension)
    data = MidpointData(table, env.dimension)
    tp = params.train
    tr_ids, va_ids, te_ids = split_pairs(data.pair_ids, tp.n_test, tp.val_fraction, params.seed)
    xn = normalise_inputs(data.x, env)
    yn = normalise(data.y, env)
    tr, va, te = data.rows(tr_ids), data.rows(va_ids), data.rows(te_ids)
    half = (np.asarray(env.bounds.high) - np.asarray(env.bounds.low)) / 2
    print(f"{env.name}: depth {args.depth} ({data.k} networks), {len(tr)} train / {len(va)} val / "
          f"{len(te)} test pairs")

    nets, t_plain = plain_torch(xn[:, tr], yn[:, tr], args.epochs, tp.batch_size, 1e-3, 1)
    with torch.no_grad():
        pred_plain = np.stack([nets[k](torch.as_tensor(xn[k, te], dtype=torch.float32)).numpy()
                               for k in range(data.k)])
    cfg = TrainConfig(hidden_layers=tp.hidden_layers, hidden_units=tp.hidden_units,
                      batch_size=tp.batch_size, lr=tp.lr, max_epochs=tp.max_epochs,
                      patience=tp.patience, lr_decay=tp.lr_decay, seed=1)
    threads = args.threads or params.resources.workers  # as the train stage runs it
    model, _, info = train_batched(xn[:, tr], yn[:, tr], xn[:, va], yn[:, va], cfg, threads=threads)
    pred_ours = forward_numpy(model.numpy_layers(), xn[:, te].astype(np.float32))

    def err(pred):
        e = np.linalg.norm((pred - yn[:, te]) * half, axis=2)
        return np.median(e), e.mean()

    mp, ap_ = err(pred_plain)
    mo, ao = err(pred_ours)
    print(f"plain torch, {args.epochs} epochs: {t_plain:6.2f} s   test midpoint error median "
          f"{mp:.4f} mean {ap_:.4f}")
    print(f"ours ({info['epochs_run']} epochs, {threads} thread(s), best val {info['best_epochs']}): "
          f"{info['train_seconds']:6.2f} s   test midpoint error median {mo:.4f} mean {ao:.4f}")
    print(f"speed-up x{t_plain / info['train_seconds']:.1f}; error ratio ours/plain "
          f"(median) {mo / mp:.3f}; paper: 2.4 s")


if __name__ == "__main__":
    main()
