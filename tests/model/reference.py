"""Float64 NumPy re-implementations written from the contract, independent of grid_sample."""

from __future__ import annotations

import numpy as np


def bilinear_np(grid: np.ndarray, x: float, y: float, extent: tuple[float, float, float, float]) -> np.ndarray:
    """Sample a (K, H, W) map at metric (x, y); cell (i, j) centred at x_min+(i+.5)dx, y_min+(j+.5)dy; 0 outside."""
    x_min, x_max, y_min, y_max = extent
    k, h, w = grid.shape
    fi = (x - x_min) / ((x_max - x_min) / h) - 0.5  # continuous row index
    fj = (y - y_min) / ((y_max - y_min) / w) - 0.5  # continuous column index
    i0, j0 = int(np.floor(fi)), int(np.floor(fj))
    out = np.zeros(k)
    for di in (0, 1):
        for dj in (0, 1):
            i, j = i0 + di, j0 + dj
            wt = (1 - abs(fi - i)) * (1 - abs(fj - j))
            if 0 <= i < h and 0 <= j < w:
                out += wt * grid[:, i, j]
    return out


def anchor_cost_np(logits: np.ndarray, anchors: np.ndarray, extent, weights=(1, 1, 1, -1)) -> np.ndarray:
    """c[b, a] = mean_t sum_k w_k M_hat_k(anchor[b, a, t])."""
    b, a, t = anchors.shape[:3]
    w = np.asarray(weights, dtype=np.float64)
    c = np.zeros((b, a))
    for bi in range(b):
        for ai in range(a):
            c[bi, ai] = np.mean([w @ bilinear_np(logits[bi], *anchors[bi, ai, ti, :2], extent) for ti in range(t)])
    return c


def fuse_np(scores: np.ndarray, cost: np.ndarray, lam, eps: float = 1e-6) -> np.ndarray:
    """r + lam * max(log(1 - sigmoid(c)), log eps), with log(1 - sigmoid(c)) = -log(1 + e^c) in float64."""
    log_free = -np.logaddexp(0.0, cost)
    return scores + np.reshape(lam, (-1, 1)) * np.maximum(log_free, np.log(eps))
