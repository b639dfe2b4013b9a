"""TetraConv: a convolution on the tetrahedral grid as one gather and one matmul.

For an output vertex i with table row ``t[i]`` (K source ids, -1 = missing):

    y[i] = b + sum_k W_k x[t[i, k]]          (x[-1] := 0)

i.e. the rows x[t[i]] are gathered into (K * C,) and multiplied by the weight
(C_out, K * C) (column k * C + c multiplies slot k, channel c). The same op serves the
same-level conv (table = `Level.neighbors`, self + 15 direction bins), the strided conv down
(table = `Hierarchy.down[l]`, children in the finer level) and the transposed conv up
(table = `Hierarchy.up[l]`, parents in the coarser level).

Implementation (see BENCHMARKS.md, "TetraConv"): the zero row is appended once per call
(missing entries point at it), and rows are processed in chunks small enough that the
gathered block (rows, K * C) stays in cache while the matmul reads it: on this CPU that is
several times faster than gathering the whole (N, K * C) matrix first. The backward pass
re-gathers each chunk instead of keeping the gathered matrix (K times the input's memory)
and scatters the input gradient with index_add_. `tetra_conv_dense` is the plain
gather-then-matmul version (autograd does the backward), kept as the reference.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

#: Gathered bytes per chunk on CPU (the cache-sized block; tuned in bench/tetraconv.py).
CPU_CHUNK_BYTES = 1 << 20
#: On accelerators one big block is fastest; the cap bounds the transient memory.
DEVICE_CHUNK_BYTES = 1 << 28


def padded_index(table, num_source: int) -> torch.Tensor:
    """(N_out * K,) int64: `table` (N_out, K) flattened with -1 -> `num_source` (the zero row).

    A numpy table gives a CPU tensor (built with torch.from_numpy, so a default-device
    context such as "meta" does not apply); a tensor stays on its device. Raises ValueError
    for entries outside [-1, num_source)."""
    if isinstance(table, torch.Tensor):
        t = table
        if t.dtype != torch.int64 or t.ndim != 2:
            raise ValueError(f"table must be (N, K) int64, got {t.dtype} {tuple(t.shape)}")
        if t.numel() and (int(t.min()) < -1 or int(t.max()) >= num_source):
            raise ValueError(f"table entries must lie in [-1, {num_source})")
        return torch.where(t < 0, torch.full_like(t, num_source), t).reshape(-1).contiguous()
    t = np.asarray(table)
    if t.dtype != np.int64 or t.ndim != 2:
        raise ValueError(f"table must be (N, K) int64, got {t.dtype} {t.shape}")
    if t.size and (t.min() < -1 or t.max() >= num_source):
        raise ValueError(f"table entries must lie in [-1, {num_source})")
    return torch.from_numpy(np.where(t < 0, num_source, t).reshape(-1))


def chunk_rows(kc: int, element_size: int, device: torch.device, chunk_bytes: int | None = None) -> int:
    """Output rows per chunk so that a gathered block (rows, kc) holds about `chunk_bytes`."""
    if chunk_bytes is None:
        chunk_bytes = CPU_CHUNK_BYTES if device.type == "cpu" else DEVICE_CHUNK_BYTES
    return max(16, int(chunk_bytes // max(1, kc * element_size)))


class _TetraConvFunction(torch.autograd.Function):
    """y = gather(x, index) @ W^T + b, chunked; backward re-gathers (no (N, K*C) buffer)."""

    @staticmethod
    def forward(ctx, x, weight, bias, index, k: int, rows: int):
        bsz, n_src, c = x.shape
        n_out = index.numel() // k
        xp = torch.cat([x, x.new_zeros(bsz, 1, c)], dim=1)        # row n_src is the zero row
        out = x.new_empty(bsz, n_out, weight.shape[0])
        wt = weight.t()
        for b in range(bsz):
            src = xp[b]
            for s in range(0, n_out, rows):
                e = min(n_out, s + rows)
                a = src.index_select(0, index[s * k:e * k]).view(e - s, k * c)
                if bias is None:
                    torch.mm(a, wt, out=out[b, s:e])
                else:
                    torch.addmm(bias, a, wt, out=out[b, s:e])
        ctx.save_for_backward(xp, weight, index)
        ctx.k, ctx.rows, ctx.has_bias = k, rows, bias is not None
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        xp, weight, index = ctx.saved_tensors
        k, rows = ctx.k, ctx.rows
        need_x, need_w, need_b = ctx.needs_input_grad[:3]
        grad = grad.contiguous()
        bsz, n_out, _ = grad.shape
        c = xp.shape[2]
        # low-precision inputs accumulate their gradients in float32
        acc = torch.float32 if xp.dtype in (torch.float16, torch.bfloat16) else xp.dtype
        gxp = torch.zeros(xp.shape, dtype=acc, device=xp.device) if need_x else None
        gw = torch.zeros(weight.shape, dtype=acc, device=weight.device) if need_w else None
        for b in range(bsz):
            src = xp[b]
            for s in range(0, n_out, rows):
                e = min(n_out, s + rows)
                idx = index[s * k:e * k]
                g = grad[b, s:e]
                if need_w:
                    a = src.index_select(0, idx).view(e - s, k * c)
                    if acc == xp.dtype:
                        gw.addmm_(g.t(), a)
                    else:
                        gw.add_(torch.mm(g.t(), a))
                if need_x:
                    ga = torch.mm(g, weight).view(-1, c)
                    gxp[b].index_add_(0, idx, ga.to(acc))
        gx = gxp[:, :-1].to(xp.dtype) if need_x else None
        gw = gw.to(weight.dtype) if need_w else None
        gb = grad.sum(dim=(0, 1)) if (need_b and ctx.has_bias) else None
        return gx, gw, gb, None, None, None


def tetra_conv(x: torch.Tensor, table, weight: torch.Tensor, bias: torch.Tensor | None = None,
               chunk_bytes: int | None = None) -> torch.Tensor:
    """TetraConv of x (B, N_src, C) over `table` (N_out, K) int64 (-1 = missing) with
    weight (C_out, K * C) and bias (C_out,) -> (B, N_out, C_out). Chunked (see the module
    docstring); `TetraConv` keeps the padded index so it is not rebuilt per call."""
    k = int(table.shape[1])
    index = padded_index(table, x.shape[1]).to(x.device)
    return _apply(x, index, k, weight, bias, chunk_bytes)


def _apply(x, index, k, weight, bias, chunk_bytes):
    if x.ndim != 3:
        raise ValueError(f"x must be (B, N, C), got {tuple(x.shape)}")
    c = x.shape[2]
    if weight.shape[1] != k * c:
        raise ValueError(f"weight {tuple(weight.shape)} does not match K={k} x C={c}")
    if torch.is_autocast_enabled(x.device.type):
        # a custom Function is not autocast by torch: cast here, as a Linear would be (the
        # backward accumulates the low-precision gradients in float32)
        dt = torch.get_autocast_dtype(x.device.type)
        x, weight = x.to(dt), weight.to(dt)
        bias = None if bias is None else bias.to(dt)
    rows = chunk_rows(k * c, x.element_size(), x.device, chunk_bytes)
    return _TetraConvFunction.apply(x.contiguous(), weight, bias, index, k, rows)


def tetra_conv_dense(x: torch.Tensor, table, weight: torch.Tensor,
                     bias: torch.Tensor | None = None) -> torch.Tensor:
    """The reference TetraConv: one gather into (B, N_out, K, C), one matmul; plain autograd.

    Same arguments and result as `tetra_conv` (it holds the whole gathered tensor)."""
    bsz, n_src, c = x.shape
    k = int(table.shape[1])
    index = padded_index(table, n_src).to(x.device)
    xp = torch.cat([x, x.new_zeros(bsz, 1, c)], dim=1)
    g = xp.index_select(1, index).view(bsz, -1, k * c)
    y = g @ weight.t()
    return y if bias is None else y + bias


class TetraConv(nn.Module):
    """TetraConv over a fixed table: `forward(x (B, N_src, C_in)) -> (B, N_out, C_out)`.

    table: (N_out, K) int64 into the source vertices, -1 = missing (a neighbour table, or a
    hierarchy's down / up table). num_source: N_src (default N_out: a same-level conv).
    The table is a non-persistent buffer: state dicts hold only weights, so they load into
    the same network built on a pruned hierarchy. Initialisation: uniform +-1/sqrt(K C_in)
    (torch.nn.Linear's default for the same fan-in).
    """

    def __init__(self, in_channels: int, out_channels: int, table, num_source: int | None = None,
                 bias: bool = True, chunk_bytes: int | None = None):
        super().__init__()
        t = np.asarray(table.cpu() if isinstance(table, torch.Tensor) else table)
        if t.ndim != 2:
            raise ValueError(f"table must be (N_out, K), got shape {t.shape}")
        self.in_channels, self.out_channels = int(in_channels), int(out_channels)
        self.kernel_size = int(t.shape[1])
        self.num_source = int(t.shape[0] if num_source is None else num_source)
        self.num_out = int(t.shape[0])
        self.chunk_bytes = chunk_bytes
        self.table = t.astype(np.int64)          # host copy: pruning's reach analysis reads it
        self.register_buffer("index", padded_index(self.table, self.num_source), persistent=False)
        self.weight = nn.Parameter(torch.empty(out_channels, self.kernel_size * in_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        bound = 1.0 / math.sqrt(self.kernel_size * self.in_channels)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 3 or x.shape[1] != self.num_source or x.shape[2] != self.in_channels:
            raise ValueError(f"TetraConv expects (B, {self.num_source}, {self.in_channels}), "
                             f"got {tuple(x.shape)}")
        return _apply(x, self.index, self.kernel_size, self.weight, self.bias, self.chunk_bytes)

    def reach(self, needed: np.ndarray) -> np.ndarray:
        """(N_src,) bool: source vertices the outputs `needed` (N_out,) bool read."""
        src = np.zeros(self.num_source, bool)
        rows = self.table[np.asarray(needed, bool)]
        src[rows[rows >= 0]] = True
        return src

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel={self.kernel_size}, "
                f"{self.num_source} -> {self.num_out} vertices")


__all__ = ["TetraConv", "chunk_rows", "padded_index", "tetra_conv", "tetra_conv_dense"]
