"""The blobby implicit field of spherical primitives (pure functions and a thin holder).

Each primitive ``i`` has a centre ``c_i`` and a radius ``e_i`` in chart units and contributes

    f_i(x) = exp(k · (1 − |x − c_i|² / e_i²)),

with the stickiness ``k`` (5 by default, as in the paper): an isolated primitive's iso-surface
``f_i = 1`` is the sphere of radius ``e_i`` and ``k`` sets how strongly neighbours blend. The field
is ``f = Σ_i f_i`` and the valid set is ``f >= iso`` (``iso = 1``).

Everything is computed through the **level** ``g(x) = log f(x) − log iso`` as a log-sum-exp, which
is finite and smooth everywhere: far from all primitives ``f`` underflows to 0 but ``g`` keeps a
gradient pointing back to the nearest primitive, which the clamp and the penalty rely on.
Evaluation is chunked so that memory stays bounded for any batch size.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
import torch.autograd.forward_ad as fwAD

__all__ = [
    "EXP_FLOOR",
    "FAST_CHUNK",
    "BlobField",
    "activations",
    "blob_level",
    "blob_level_and_grad",
    "needs_x_grad",
]

_CHUNK = 1 << 16
#: Floor of ``a_i − max_j a_j`` before the exponential. Below it a primitive's share of the sum is
#: under ``e⁻⁶⁰ ≈ 1e-26`` (far below float64 rounding of a sum whose largest term is 1); without
#: it far primitives send ``exp`` into slow subnormal results.
EXP_FLOOR = -60.0
#: Rows per block of the fused path: a ``(FAST_CHUNK, P)`` float64 block stays in the CPU cache.
FAST_CHUNK = 2048


def activations(
    x: torch.Tensor, centres: torch.Tensor, radii: torch.Tensor, k: float
) -> torch.Tensor:
    """``a_i(x) = k (1 − |x − c_i|² / e_i²)`` for flat ``x (n, 3)`` → ``(n, P)`` (one matmul)."""
    inv = k / (radii * radii)  # (P,)
    lin = x @ (2.0 * centres * inv[:, None]).T  # (n, P)
    const = k - inv * (centres * centres).sum(-1)  # (P,)
    return lin - (x * x).sum(-1, keepdim=True) * inv + const


class _BlobLevel(torch.autograd.Function):
    """``logsumexp_i a_i(x)`` with a hand-written backward (one saved (n, P) block, no graph)."""

    @staticmethod
    def forward(ctx, x, centres, radii, k):  # type: ignore[override]
        a = activations(x, centres, radii, k)
        m = a.amax(-1, keepdim=True)
        soft = (a - m).clamp_min_(EXP_FLOOR).exp_()
        total = soft.sum(-1, keepdim=True)
        lse = (m + torch.log(total))[:, 0]
        if any(ctx.needs_input_grad[:3]):
            # Keep the softmax weights for the backward pass (one chunk of (n, P) at a time).
            ctx.save_for_backward(x, centres, radii, a, soft.div_(total))
        ctx.k = k
        return lse

    @staticmethod
    def backward(ctx, gout):  # type: ignore[override]
        x, c, e, a, soft = ctx.saved_tensors
        k = ctx.k
        w = soft * gout[:, None]  # (n, P): d lse / d a_i, times gout
        s = 2.0 * k / (e * e)  # (P,)
        gx = gc = ge = None
        if ctx.needs_input_grad[0]:
            ws = w * s
            gx = ws @ c - ws.sum(-1, keepdim=True) * x
        if ctx.needs_input_grad[1]:
            gc = (w.T @ x - w.sum(0)[:, None] * c) * s[:, None]
        if ctx.needs_input_grad[2]:
            ge = (2.0 / e) * (k * w.sum(0) - (w * a).sum(0))
        return gx, gc, ge, None


def _tables(
    centres: torch.Tensor, radii: torch.Tensor, k: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The primitives as two small matrices for the fused path (no gradient flows through them).

    ``W (5, P)``: ``a_i(x) = [x, |x|², 1] @ W[:, i]`` — the activations as one matrix product;
    ``G (P, 5)``: rows ``(s_i c_i, s_i, 1)`` with ``s_i = 2k / e_i²``, so that for unnormalised
    softmax weights ``E (n, P)`` the product ``E @ G`` holds ``Σ E_i s_i c_i``, ``Σ E_i s_i`` and
    ``Σ E_i`` (the gradient's numerators and the normaliser).
    """
    c, e = centres.detach(), radii.detach()
    inv = k / (e * e)
    w = torch.cat(
        (2.0 * c * inv[:, None], -inv[:, None], (k - inv * (c * c).sum(-1))[:, None]), -1
    ).T.contiguous()
    s = 2.0 * inv
    g = torch.cat((c * s[:, None], s[:, None], torch.ones_like(s)[:, None]), -1).contiguous()
    return w, g


def _fused_level(
    flat: torch.Tensor, w: torch.Tensor, g: torch.Tensor, with_grad: bool
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``lse (n,)`` and, when asked, ``∇lse (n, 3)`` at flat points ``(n, 3)``, in small blocks.

    Each block of ``FAST_CHUNK`` rows makes one ``(rows, P)`` activation matrix that stays in the
    CPU cache: two matrix products, a row maximum, one in-place ``exp``, then a row sum (no
    gradient) or one product with ``G`` (value and gradient together).
    Values equal :func:`activations` + ``logsumexp`` to rounding (the same sums, reordered).
    """
    n = flat.shape[0]
    if n <= FAST_CHUNK:  # one block: no preallocated outputs (small batches are op-bound)
        return _fused_block(flat, w, g, with_grad)
    lse = flat.new_empty(n)
    grad = flat.new_empty(n, 3) if with_grad else None
    for s in range(0, n, FAST_CHUNK):
        ls, gs = _fused_block(flat[s : s + FAST_CHUNK], w, g, with_grad)
        lse[s : s + ls.shape[0]] = ls
        if grad is not None:
            grad[s : s + ls.shape[0]] = gs
    return lse, grad


def _fused_block(
    xs: torch.Tensor, w: torch.Tensor, g: torch.Tensor, with_grad: bool
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """One block of :func:`_fused_level`: ``a = W₄ + x W₀₋₂ + |x|² W₃`` in two in-place products."""
    a = torch.addmm(w[4], xs, w[:3])  # (rows, P)
    a.addmm_((xs * xs).sum(-1, keepdim=True), w[3:4])
    # a log-sum-exp by hand: torch.logsumexp's guards against infinite rows cost more ops, and
    # every activation is finite here
    m = a.amax(-1, keepdim=True)
    ex = a.sub_(m).clamp_min_(EXP_FLOOR).exp_()  # unnormalised softmax weights, max 1 per row
    if not with_grad:
        return (m + torch.log(ex.sum(-1, keepdim=True)))[:, 0], None
    mom = ex @ g  # (rows, 5): Σ E s c, Σ E s, Σ E
    tot = mom[:, 4:]
    return (m + torch.log(tot))[:, 0], (mom[:, :3] - mom[:, 3:4] * xs) / tot


class _FusedLevel(torch.autograd.Function):
    """``logsumexp_i a_i(x)`` differentiable in ``x`` only (reverse and forward mode).

    The gradient ``(n, 3)`` is computed with the value in one pass over each cache-sized block and
    is all that is saved: backward and the forward-mode ``jvp`` are one multiply each.
    """

    @staticmethod
    def forward(ctx, x, w, g):  # type: ignore[override]
        lse, grad = _fused_level(x, w, g, True)
        ctx.save_for_backward(grad)
        ctx.save_for_forward(grad)
        return lse

    @staticmethod
    def backward(ctx, gout):  # type: ignore[override]
        (grad,) = ctx.saved_tensors
        return grad * gout[:, None], None, None

    @staticmethod
    def jvp(ctx, tx, tw, tg):  # type: ignore[override]
        (grad,) = ctx.saved_tensors
        return (grad * tx).sum(-1)


def needs_x_grad(x: torch.Tensor) -> bool:
    """Whether a derivative with respect to ``x`` can be asked for (reverse or forward mode)."""
    if x.requires_grad and torch.is_grad_enabled():
        return True
    return fwAD.unpack_dual(x).tangent is not None


def level_from_tables(
    x: torch.Tensor, w: torch.Tensor, g: torch.Tensor, iso: float = 1.0
) -> torch.Tensor:
    """Level ``g (...)`` at chart points ``x (..., 3)`` from :func:`_tables` (the fast path).

    Differentiable in ``x`` (reverse mode and forward mode); no input checks, no synchronisation.
    """
    flat = x.reshape(-1, 3)
    if needs_x_grad(flat):
        out = _FusedLevel.apply(flat, w, g)
    else:
        out, _ = _fused_level(flat.detach(), w, g, False)
    if iso != 1.0:
        out = out - math.log(iso)
    return out.reshape(x.shape[:-1])


def blob_level(
    x: torch.Tensor, centres: torch.Tensor, radii: torch.Tensor, k: float = 5.0, iso: float = 1.0
) -> torch.Tensor:
    """Level ``g = log Σ f_i − log iso`` at chart points ``x (..., 3)`` → ``(...)``.

    Differentiable in ``x``, ``centres`` and ``radii``. When only ``x`` can need a derivative the
    fused path of :func:`level_from_tables` runs (cache-sized blocks, forward-mode capable);
    when ``centres`` or ``radii`` require grad (fitting), a fused backward keeps memory at one
    chunk of ``(n, P)``, chunked over the batch.
    """
    flat = x.reshape(-1, 3)
    c, e = centres.to(flat), radii.to(flat)
    if not ((c.requires_grad or e.requires_grad) and torch.is_grad_enabled()):
        return level_from_tables(x, *_tables(c, e, float(k)), iso)
    parts = [
        _BlobLevel.apply(flat[s : s + _CHUNK], c, e, float(k))
        for s in range(0, flat.shape[0], _CHUNK)
    ]
    out = torch.cat(parts) if parts else flat.new_zeros(0)
    return (out - math.log(iso)).reshape(x.shape[:-1])


def blob_level_and_grad(
    x: torch.Tensor, centres: torch.Tensor, radii: torch.Tensor, k: float = 5.0, iso: float = 1.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Level ``g (...)`` and its analytic gradient ``∇g (..., 3)`` at ``x (..., 3)`` (no autograd).

    ``∇g = Σ_i softmax(a)_i · (−2k / e_i²) (x − c_i)``.
    """
    flat = x.reshape(-1, 3).detach()
    w, gt = _tables(centres.to(flat), radii.to(flat), float(k))
    g, grad = _fused_level(flat, w, gt, True)
    if iso != 1.0:
        g = g - math.log(iso)
    return g.reshape(x.shape[:-1]), grad.reshape(x.shape)  # type: ignore[union-attr]


@dataclass(frozen=True)
class BlobField:
    """Primitives ``centres (P, 3)`` and ``radii (P,)`` (chart units), stickiness and iso value."""

    centres: torch.Tensor
    radii: torch.Tensor
    stickiness: float = 5.0
    iso: float = 1.0

    def __post_init__(self) -> None:
        if self.centres.ndim != 2 or self.centres.shape[-1] != 3:
            raise ValueError(f"centres: expected shape (P, 3), got {tuple(self.centres.shape)}")
        if self.radii.shape != self.centres.shape[:1]:
            raise ValueError(
                f"radii: expected shape ({self.centres.shape[0]},), got {tuple(self.radii.shape)}"
            )
        if self.centres.shape[0] == 0:
            raise ValueError("a blob field needs at least one primitive")
        if not bool((self.radii > 0).all()) or not bool(torch.isfinite(self.radii).all()):
            raise ValueError("radii: expected finite positive values")
        if not bool(torch.isfinite(self.centres).all()):
            raise ValueError("centres: expected finite values")

    @property
    def n_primitives(self) -> int:
        return int(self.centres.shape[0])

    @functools.cached_property
    def tables(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The fused path's matrices ``W (5, P)`` and ``G (P, 5)`` (see :func:`_tables`), cached."""
        return _tables(self.centres, self.radii, float(self.stickiness))

    def tables_like(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:attr:`tables` in ``x``'s dtype and device (converted when they differ)."""
        w, g = self.tables
        if w.dtype != x.dtype or w.device != x.device:
            w, g = w.to(x), g.to(x)
        return w, g

    def level(self, x: torch.Tensor) -> torch.Tensor:
        """``g(x) = log f(x) − log iso`` for ``x (..., 3)`` (this field's dtype); ``>= 0`` inside.

        Differentiable in ``x`` (reverse and forward mode); the primitives are constants here
        (fitting differentiates :func:`blob_level` with respect to them instead).
        """
        return level_from_tables(x, *self.tables_like(x), self.iso)

    def level_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Level ``(...)`` and its gradient ``(..., 3)`` at ``x (..., 3)``, without autograd."""
        flat = x.reshape(-1, 3).detach()
        g, grad = _fused_level(flat, *self.tables_like(flat), True)
        if self.iso != 1.0:
            g = g - math.log(self.iso)
        return g.reshape(x.shape[:-1]), grad.reshape(x.shape)  # type: ignore[union-attr]

    def field(self, x: torch.Tensor) -> torch.Tensor:
        """The paper's field value ``f(x) = Σ_i f_i(x)`` (``>= iso`` inside)."""
        return torch.exp(self.level(x)) * self.iso

    def to(self, dtype: torch.dtype, device: torch.device | str | None = None) -> BlobField:
        return BlobField(
            self.centres.to(dtype=dtype, device=device),
            self.radii.to(dtype=dtype, device=device),
            self.stickiness,
            self.iso,
        )
