"""Terrain property lookup at robot points, with a map gradient accumulated once per rollout.

The four property maps are re-laid out once per :func:`simulate` call into a *node table*
``[B * S * S, 4]`` (row ``b S^2 + i S + j`` holds height, stiffness, damping, friction of node
``(i, j)``). One ``index_select`` per step of the 4 corner rows of every point's cell fetches
everything a point needs for bilinear interpolation and for the analytic slope of the bilinear
height.

Backward: a plain ``index_select`` (or ``grid_sample``) allocates and zero-fills a table-sized
gradient at every step (measured: the dominant cost of the backward pass). :class:`CornerTable` instead adds each
step's point gradients in place into ONE table-sized buffer; a tiny "token" tensor computed from
the table is an input of every step's gather, so autograd runs the token's backward after all the
gathers' backwards, and it hands the accumulated buffer to the table (and thus to the terrain).
"""
from __future__ import annotations

import torch


def corner_table(stacked: torch.Tensor) -> torch.Tensor:
    """``[B, C, S, S]`` maps -> ``[B * S * S, C]`` node table (row ``b S^2 + i S + j``); the four
    corners of a cell are rows ``n, n + S, n + 1, n + S + 1``."""
    B, C, S, _ = stacked.shape
    return stacked.permute(0, 2, 3, 1).reshape(B * S * S, C).contiguous()


class _Accumulator:
    """Shared state of one table: the detached table and its gradient buffer."""

    __slots__ = ("table", "buf")

    def __init__(self, table: torch.Tensor):
        self.table = table.detach()
        self.buf = None


class _Token(torch.autograd.Function):
    @staticmethod
    def forward(ctx, table, acc):
        ctx.acc = acc
        return table.new_zeros(1)

    @staticmethod
    def backward(ctx, grad):
        acc = ctx.acc
        buf, acc.buf = acc.buf, None  # a later backward pass (retain_graph) starts from zero again
        if buf is None:
            buf = torch.zeros_like(acc.table)
        return buf, None


class _Gather(torch.autograd.Function):
    @staticmethod
    def forward(ctx, token, acc, idx):
        ctx.acc = acc
        ctx.save_for_backward(idx)
        return acc.table.index_select(0, idx)

    @staticmethod
    def backward(ctx, grad):
        (idx,) = ctx.saved_tensors
        acc = ctx.acc
        if acc.buf is None:
            acc.buf = torch.zeros_like(acc.table)
        # index_put_(accumulate) measured faster and steadier than index_add_ (a scatter_add) on 2 cores
        acc.buf.index_put_((idx,), grad, accumulate=True)
        return torch.zeros(1, dtype=grad.dtype, device=grad.device), None, None


class CornerTable:
    """Gather rows of a corner table; differentiable w.r.t. the table via one accumulated buffer.

    ``accumulate=False`` uses a plain ``index_select`` (autograd materialises a table-sized
    gradient per call: used by the adjoint path and by the reference engine).
    """

    def __init__(self, table: torch.Tensor, accumulate: bool = True):
        self.table = table
        self.differentiable = table.requires_grad and torch.is_grad_enabled()
        self.accumulate = accumulate and self.differentiable
        if self.accumulate:
            self._acc = _Accumulator(table)
            self._token = _Token.apply(table, self._acc)

    def gather(self, idx: torch.Tensor) -> torch.Tensor:
        """``idx [M]`` long row indices -> ``[M, 16]``."""
        if self.accumulate:
            return _Gather.apply(self._token, self._acc, idx)
        return self.table.index_select(0, idx)
