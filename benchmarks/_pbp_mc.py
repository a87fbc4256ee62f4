"""Monte Carlo oracle for PBP networks: sample weights from q and inputs from N(m, S).

Independent of the model's propagation code: it reads the posterior through the public
``PBPModel.layer_moments()`` / ``normalisation`` and runs a plain ReLU network with the
reference's ``1/sqrt(V_{l-1}+1)`` scaling, one independent weight draw per sample (drawn by
the exact local reparameterisation of each layer's pre-activations).
"""
from __future__ import annotations

import numpy as np


def mc_moments(model, m, S, n_samples=100_000, rng=None, chunk=4000):
    """Monte Carlo ``(mean [E], cov [E, E], C [D, E], se_mean [E], se_var [E])`` of the latent
    f(x) with ``w ~ q`` (independent per sample) and ``x ~ N(m, S)`` (original units)."""
    rng = np.random.default_rng(0) if rng is None else rng
    layers = model.layer_moments()
    xm, xs, ym, ys = model.normalisation
    D = len(xm)
    E = layers[0][0].shape[0]
    L = np.linalg.cholesky(S + 1e-300 * np.eye(D)) if np.any(S) else np.zeros((D, D))
    xs_all, fs_all = [], []
    done = 0
    while done < n_samples:
        k = min(chunk, n_samples - done)
        x = m + rng.standard_normal((k, D)) @ L.T
        z = np.broadcast_to(((x - xm) / xs)[:, None, :], (k, E, D))
        for li, (M, V) in enumerate(layers):
            # local reparameterisation, exact in distribution: within one sampled network the
            # units of a layer have independent weights, so given z the pre-activations are
            # independent N(M z, V z^2) -- sampling them equals sampling the weights.
            z1 = np.concatenate([z, np.ones((k, E, 1))], axis=2)
            mean_a = np.einsum("eij,kej->kei", M, z1)
            var_a = np.einsum("eij,kej->kei", V, z1 * z1)
            a = (mean_a + np.sqrt(var_a) * rng.standard_normal(mean_a.shape)) / np.sqrt(M.shape[2])
            z = a if li == len(layers) - 1 else np.maximum(a, 0.0)
        xs_all.append(x)
        fs_all.append(z[:, :, 0] * ys + ym)
        done += k
    X = np.concatenate(xs_all)
    F = np.concatenate(fs_all)
    mean = F.mean(0)
    cov = np.cov(F.T).reshape(E, E)
    C = (X - X.mean(0)).T @ (F - mean) / (len(F) - 1)
    n = len(F)
    se_mean = np.sqrt(np.diag(cov) / n)
    c4 = ((F - mean) ** 4).mean(0)
    se_var = np.sqrt(np.maximum(c4 - np.diag(cov) ** 2, 0) / n)
    return mean, cov, C, se_mean, se_var
