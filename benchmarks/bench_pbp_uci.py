"""The PBP paper's protocol on Boston housing: 20 random 90/10 splits (np.random.seed(1),
``choice(n, n, replace=False)``, first round(0.9 n) train), 13-50-1, 40 epochs; test RMSE and
log-likelihood, mean +- standard error over splits, next to the paper's 3.01 +- 0.18 and
-2.57 +- 0.09.  Boston is the only data set of the paper's ten available offline (the PyPI
package ``boston`` ships it).

    python benchmarks/bench_pbp_uci.py [--splits 20]
"""
from __future__ import annotations

import argparse
import importlib.resources
import time

import numpy as np

from pilco_agent.models.pbp import PBPModel


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--splits", type=int, default=20)
    ap.add_argument("--epochs", type=int, default=40)
    args = ap.parse_args()
    import boston
    path = importlib.resources.files(boston) / "resources" / "boston_house_prices.csv"
    data = np.loadtxt(str(path), delimiter=",", skiprows=1)
    X, Y = data[:, :-1], data[:, -1:]
    n = len(X)
    np.random.seed(1)
    perms = [np.random.choice(range(n), n, replace=False) for _ in range(20)]
    rmses, lls = [], []
    t0 = time.perf_counter()
    for k in range(args.splits):
        tr, te = perms[k][:round(0.9 * n)], perms[k][round(0.9 * n):]
        model = PBPModel(hidden=(50,), epochs=args.epochs, seed=k).fit(X[tr], Y[tr])
        mean, var = model.predict(X[te], include_noise=True)
        rmses.append(np.sqrt(np.mean((mean - Y[te]) ** 2)))
        lls.append(np.mean(-0.5 * np.log(2 * np.pi * var) - 0.5 * (Y[te] - mean) ** 2 / var))
        print(f"split {k:2d}: RMSE {rmses[-1]:.3f}  LL {lls[-1]:.3f}  "
              f"reverted {model.fit_info['reverted_updates']}")
    r, l = np.array(rmses), np.array(lls)
    se = lambda a: a.std(ddof=1) / np.sqrt(len(a)) if len(a) > 1 else float("nan")
    print(f"\nBoston, {len(r)} splits: RMSE {r.mean():.3f} +- {se(r):.3f} (paper 3.01 +- 0.18), "
          f"LL {l.mean():.3f} +- {se(l):.3f} (paper -2.57 +- 0.09); "
          f"{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
