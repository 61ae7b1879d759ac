"""Fused inference kernels: bias + LayerNorm + ReLU after a matrix product, in one pass.

The network's per-point MLPs are ``Linear → LayerNorm → ReLU``; in plain torch each layer costs
the matrix product plus four memory passes (addmm's copy of the broadcast bias, LayerNorm's
read and write, ReLU's), and a max-pool after the last layer reads the whole activation once
more. Here the product stays with torch (``torch.mm``, BLAS) and ``native/fused.c`` does the
rest in one pass per row, in place or straight into the pooled output; the refiner's first local
feature layer (a ``Linear(3, C)`` of grouped relative coordinates) never materialises the
groups at all. Rows are independent, so a row's result does not depend on its batch-mates.

Used where they beat the plain layers (docs/history.md): the refiner's local feature and its
graph convolutions (gather-mean by ``embedding_bag``). The plain MLPs and the encoder stay on
torch's layers: fused, they were no faster there.

Only for inference: float32 CPU tensors without autograd (:func:`usable`). Everything else (and
a build without the kernel, or ``KITTISHAPE_FUSED=0``) takes the modules' plain torch layers;
the two agree to float32 rounding (the mean and variance are summed in another order),
``tests/test_model.py`` checks it.
"""

from __future__ import annotations

import threading

import torch
from torch import nn

from kittishape import settings
from kittishape.native import fused_kernel as _fused_native  # None: the plain torch layers

_ENABLED = _fused_native is not None and settings.fused_enabled()
_PAR_MIN = 1 << 16  # row values from which the kernel splits rows over the torch thread count


_scratch = threading.local()


def scratch(slot: str, *shape: int) -> torch.Tensor:
    """A float32 buffer of ``shape`` that is reused by the next request for ``slot`` (per
    thread): for intermediates only. A fresh multi-MB tensor costs page faults on every call
    (the allocator hands large blocks back to the OS), which took as long as the matrix
    product writing into it."""
    n = 1
    for d in shape:
        n *= d
    bufs = getattr(_scratch, "bufs", None)
    if bufs is None:
        bufs = _scratch.bufs = {}
    buf = bufs.get(slot)
    if buf is None or buf.numel() < n:
        buf = bufs[slot] = torch.empty(n)
    return buf[:n].view(*shape)


def release_scratch() -> None:
    """Free this thread's scratch buffers."""
    _scratch.bufs = {}


def usable(x: torch.Tensor) -> bool:
    """Whether the fused kernels apply to ``x``: built and enabled, float32 on the CPU, no
    autograd, no autocast (which would run the plain layers' products in bf16)."""
    return (_ENABLED and x.dtype == torch.float32 and x.device.type == "cpu"
            and not torch.is_grad_enabled() and not torch.is_autocast_enabled("cpu"))


def _threads(values: int) -> int:
    return max(1, torch.get_num_threads()) if values >= _PAR_MIN else 1


def _f32(t: torch.Tensor) -> torch.Tensor:
    return t.detach().to(torch.float32).contiguous()


def mm(a: torch.Tensor, w: torch.Tensor, slot: str | None = None) -> torch.Tensor:
    """``a @ w.T`` (a Linear's product without its bias), into scratch buffer ``slot`` if
    given."""
    if slot is None:
        return torch.mm(a, w.t())
    return torch.mm(a, w.t(), out=scratch(slot, a.shape[0], w.shape[0]))


def ln_relu(y: torch.Tensor, bias: torch.Tensor | None, norm: nn.LayerNorm, group: int = 0
            ) -> torch.Tensor:
    """``relu(norm(y + bias))`` for a (R, C) float32 contiguous ``y``.

    Args:
        bias: (C,), or (G, C) with R a multiple of G: row r takes bias row ``r // (R // G)``
            (a per-cloud term); None: no bias.
        group: 0 writes the result into ``y`` and returns it; > 0 returns the max over each
            ``group`` consecutive rows, (R // group, C), and leaves ``y`` as it was.
    """
    r, c = y.shape
    if not y.is_contiguous():
        raise ValueError("ln_relu: y must be contiguous")
    b = torch.zeros(1, c) if bias is None else _f32(bias).reshape(-1, c)
    out = torch.empty((r // group if group else 0), c)
    _fused_native.ln_relu(y.numpy(), r, c, b.numpy(), b.shape[0], _f32(norm.weight).numpy(),
                          _f32(norm.bias).numpy(), float(norm.eps), group, out.numpy(),
                          _threads(r * c))
    return out if group else y


def ball_linear_ln_relu(points: torch.Tensor, centres: torch.Tensor, idx: torch.Tensor,
                        radius: float, linear: nn.Linear, norm: nn.LayerNorm,
                        slot: str | None = None) -> torch.Tensor:
    """``relu(norm(linear((points[idx] − centre) / radius)))`` without the grouped tensor.

    Args:
        points: (B, N, 3); centres: (B, M, 3); idx: (B, M, k) int64 into each cloud's points.

    Returns:
        (B · M · k, C) float32, rows in (cloud, centre, slot) order; in scratch buffer
        ``slot`` if given.
    """
    b, m, k = idx.shape
    n = points.shape[1]
    c = linear.out_features
    out = torch.empty(b * m * k, c) if slot is None else scratch(slot, b * m * k, c)
    bias = _f32(linear.bias) if linear.bias is not None else torch.zeros(c)
    _fused_native.ball_linear_ln_relu(
        _f32(points).numpy(), _f32(centres).numpy(), idx.contiguous().numpy(), b, n, m, k,
        float(radius), _f32(linear.weight).numpy(), bias.numpy(), c, _f32(norm.weight).numpy(),
        _f32(norm.bias).numpy(), float(norm.eps), out.numpy(), _threads(b * m * k * c))
    return out
