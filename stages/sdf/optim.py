"""Adam on the touched rows of a dense grid table (the dense update over the whole grid dominates otherwise)."""
from __future__ import annotations

from typing import Literal

import torch

# Adam's second moment. ``per_entry`` (the usual Adam): every row moves about ``lr`` a step whatever its gradient's
# size, so a row that a few rays read at random random-walks as fast as a row the whole batch agrees on, and a
# spatially smooth gradient gives a step that is not smooth. ``shared``: one RMS for the whole table, so the step is
# the (momentum) gradient itself scaled: smooth gradients give smooth steps. ``blend``: the denominator is the sum of
# both, Adam's step where a row's gradient is well above the table's RMS, a gradient step where it is below.
SecondMoment = Literal["per_entry", "shared", "blend"]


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
        self.mode = second_moment
        self.m = torch.zeros_like(table)
        self.v = torch.zeros_like(table) if second_moment != "shared" else table.new_zeros(0, table.shape[1])  # [V, D]
        self.v_shared = table.new_zeros(1, table.shape[1])  # [1, D] EMA of the mean squared gradient of the step's rows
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
        correction = 1 - b2**self.t
        denom = torch.zeros_like(grad)
        if self.mode != "per_entry":
            self.v_shared.mul_(b2).add_((grad * grad).mean(0, keepdim=True), alpha=1 - b2)
            denom += (self.v_shared / correction).sqrt()
        if self.mode != "shared":
            v = self.v.index_select(0, rows).mul_(b2).addcmul_(grad, grad, value=1 - b2)
            self.v.index_copy_(0, rows, v)
            denom += (v / correction).sqrt_()
        update = m.div_(denom.add_(self.eps)).mul_(self.lr * lr_factor / (1 - b1**self.t))
        self.table.index_add_(0, rows, update, alpha=-1)

    def state_dict(self) -> dict:
        return {"m": self.m, "v": self.v, "v_shared": self.v_shared, "t": self.t}

    def load_state_dict(self, state: dict) -> None:
        self.m.copy_(state["m"])
        self.v.copy_(state["v"])
        self.v_shared.copy_(state["v_shared"])
        self.t = int(state["t"])
