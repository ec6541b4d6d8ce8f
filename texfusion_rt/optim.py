"""Adam (Kingma and Ba 2015) for the colour field: dense on the MLP, sparse per row on the hash table.

Both optimizers update their parameters in place, in float32, and own their moments; a fit
builds them once and calls ``step`` with each iteration's gradients.

Notation (code name -> symbol): ``g`` -> g_t, ``m``, ``v`` -> the first and second moments m_t,
v_t, ``b1, b2`` -> beta_1, beta_2, ``lr`` -> alpha, ``eps`` -> epsilon, ``t`` -> the step count.
One step is

    m_t = beta_1 m_{t-1} + (1 - beta_1) g_t
    v_t = beta_2 v_{t-1} + (1 - beta_2) g_t^2
    theta_t = theta_{t-1} - alpha m_hat / (sqrt(v_hat) + epsilon),
    m_hat = m_t / (1 - beta_1^t), v_hat = v_t / (1 - beta_2^t)
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .hashgrid import gather_rows, scatter_rows

__all__ = ["Adam", "SparseRowAdam"]


class Adam:
    """Dense Adam over float32 arrays, each updated in place.

    params : the arrays to train (any shapes, float32); ``step`` writes into them.
    lr, betas, eps : alpha, (beta_1, beta_2) and epsilon.
    """

    def __init__(self, params: Sequence[np.ndarray], *, lr: float, betas: tuple[float, float],
                 eps: float) -> None:
        self.params = list(params)
        self.lr = lr
        self.betas = betas
        self.eps = eps
        self.t = 0
        self.m = [np.zeros_like(p) for p in self.params]
        self.v = [np.zeros_like(p) for p in self.params]

    def step(self, grads: Sequence[np.ndarray]) -> None:
        """One Adam step; grads[i] has the shape of params[i] (cast to float32 if it is not)."""
        b1, b2 = self.betas
        self.t += 1
        bc1 = 1 - b1 ** self.t  # 1 - beta_1^t
        bc2 = 1 - b2 ** self.t  # 1 - beta_2^t
        for p, gp, mp, vp in zip(self.params, grads, self.m, self.v):
            gp = gp.astype(np.float32, copy=False)
            mp *= np.float32(b1)
            mp += np.float32(1 - b1) * gp
            vp *= np.float32(b2)
            vp += np.float32(1 - b2) * gp * gp
            p -= np.float32(self.lr / bc1) * mp / (np.sqrt(vp / np.float32(bc2)) + np.float32(self.eps))


class SparseRowAdam:
    """Adam on the rows of one (M, F) float32 table, stepping only the rows it is given.

    Rows with a zero gradient take no step and keep their moments (sparse Adam, instant-NGP
    section 4), so ``t`` counts the steps of each row and each row's bias correction uses its
    own count. The corrections are looked up per count: ``corr1[t] = alpha / (1 - beta_1^t)``
    and ``corr2[t] = 1 / sqrt(1 - beta_2^t)``, float32, for t up to ``max_steps``.

    table : (M, F) float32, updated in place. max_steps : the most steps any row will take.
    lr, betas, eps : alpha, (beta_1, beta_2) and epsilon.
    """

    def __init__(self, table: np.ndarray, *, lr: float, betas: tuple[float, float], eps: float,
                 max_steps: int) -> None:
        b1, b2 = betas
        self.table = table
        self.betas = betas
        self.eps = eps
        self.m = np.zeros_like(table)
        self.v = np.zeros_like(table)
        self.steps = np.zeros(table.shape[0], np.int32)
        t_all = np.arange(max_steps + 1, dtype=np.float64)
        with np.errstate(divide="ignore"):  # t = 0 is never looked up
            self.corr1 = (lr / (1 - b1 ** t_all)).astype(np.float32)
            self.corr2 = (1 / np.sqrt(1 - b2 ** t_all)).astype(np.float32)

    def step(self, rows: np.ndarray, grads: np.ndarray) -> None:
        """One Adam step of ``rows`` (u,) integer, unique, with gradients ``grads`` (u, F) float32."""
        b1, b2 = self.betas
        F = self.table.shape[1]
        t = self.steps[rows] + 1
        self.steps[rows] = t
        # rows flattened to (u * F,): every operation below runs on contiguous vectors
        gf = grads.reshape(-1)
        m = gather_rows(self.m, rows).reshape(-1)
        v = gather_rows(self.v, rows).reshape(-1)
        m *= np.float32(b1)
        m += np.float32(1 - b1) * gf
        v *= np.float32(b2)
        v += np.float32(1 - b2) * (gf * gf)
        scatter_rows(self.m, rows, m.reshape(-1, F))
        scatter_rows(self.v, rows, v.reshape(-1, F))
        step = np.repeat(self.corr1[t], F) * m / (np.sqrt(v) * np.repeat(self.corr2[t], F) + np.float32(self.eps))
        scatter_rows(self.table, rows, (gather_rows(self.table, rows).reshape(-1) - step).reshape(-1, F))
