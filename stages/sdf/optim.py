"""Adam on the touched rows of a dense grid table (the dense update over the whole grid dominates otherwise)."""
from __future__ import annotations

from typing import Literal

import torch

# Adam's second moment: one per table entry (the usual Adam) or one for the whole table. Per entry, every row moves
# about ``lr`` a step whatever its gradient's size, so a row that a few rays read at random random-walks as fast as a
# row the whole batch agrees on, and a spatially smooth gradient gives a step that is not smooth. Shared, the step is
# the (momentum) gradient itself scaled by one global RMS: smooth gradients give smooth steps.
SecondMoment = Literal["per_entry", "shared"]


class SparseAdam:
    """Lazy Adam: only the rows given to :meth:`step` move; untouched rows keep their parameters and moments."""

    def __init__(
        self, table: torch.Tensor, lr: float, betas: tuple[float, float] = (0.9, 0.99), eps: float = 1e-15,
        second_moment: SecondMoment = "per_entry",
    ):  # fmt: skip
        self.table = table  # [V, D], updated in place
        self.lr = lr
        self.betas = betas
        self.eps = eps
        self.shared = second_moment == "shared"
        self.m = torch.zeros_like(table)
        self.v = torch.zeros(1, table.shape[1], dtype=table.dtype, device=table.device) if self.shared else torch.zeros_like(table)
        self.t = 0

    @torch.no_grad()
    def step(self, rows: torch.Tensor, grad: torch.Tensor, lr_factor: float = 1.0) -> None:
        """Adam update of ``table[rows]`` [U] with gradient [U, D] (global step count for the bias correction)."""
        self.t += 1
        if len(rows) == 0:
            return
        b1, b2 = self.betas
        m = self.m.index_select(0, rows).mul_(b1).add_(grad, alpha=1 - b1)
        self.m.index_copy_(0, rows, m)
        if self.shared:  # the RMS over the rows that have a gradient this step
            v = self.v.mul_(b2).add_((grad * grad).mean(0, keepdim=True), alpha=1 - b2)
        else:
            v = self.v.index_select(0, rows).mul_(b2).addcmul_(grad, grad, value=1 - b2)
            self.v.index_copy_(0, rows, v)
        denom = (v / (1 - b2**self.t)).sqrt_().add_(self.eps)
        update = m.div_(denom).mul_(self.lr * lr_factor / (1 - b1**self.t))
        self.table.index_add_(0, rows, update, alpha=-1)

    def state_dict(self) -> dict:
        return {"m": self.m, "v": self.v, "t": self.t}

    def load_state_dict(self, state: dict) -> None:
        self.m.copy_(state["m"])
        self.v.copy_(state["v"].expand_as(self.v))
        self.t = int(state["t"])
