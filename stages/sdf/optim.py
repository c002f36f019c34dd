"""Adam on the touched rows of a dense grid table (the dense update over the whole grid dominates otherwise)."""
from __future__ import annotations

import torch


class SparseAdam:
    """Lazy Adam: only the rows given to :meth:`step` move; untouched rows keep their parameters and moments."""

    def __init__(self, table: torch.Tensor, lr: float, betas: tuple[float, float] = (0.9, 0.99), eps: float = 1e-15):
        self.table = table  # [V, D], updated in place
        self.lr = lr
        self.betas = betas
        self.eps = eps
        self.m = torch.zeros_like(table)
        self.v = torch.zeros_like(table)
        self.t = 0

    @torch.no_grad()
    def step(self, rows: torch.Tensor, grad: torch.Tensor, lr_factor: float = 1.0) -> None:
        """Adam update of ``table[rows]`` [U] with gradient [U, D] (global step count for the bias correction)."""
        self.t += 1
        if len(rows) == 0:
            return
        b1, b2 = self.betas
        m = self.m.index_select(0, rows).mul_(b1).add_(grad, alpha=1 - b1)
        v = self.v.index_select(0, rows).mul_(b2).addcmul_(grad, grad, value=1 - b2)
        self.m.index_copy_(0, rows, m)
        self.v.index_copy_(0, rows, v)
        denom = (v / (1 - b2**self.t)).sqrt_().add_(self.eps)
        update = m.div_(denom).mul_(self.lr * lr_factor / (1 - b1**self.t))
        self.table.index_add_(0, rows, update, alpha=-1)

    def state_dict(self) -> dict:
        return {"m": self.m, "v": self.v, "t": self.t}

    def load_state_dict(self, state: dict) -> None:
        self.m.copy_(state["m"])
        self.v.copy_(state["v"])
        self.t = int(state["t"])
