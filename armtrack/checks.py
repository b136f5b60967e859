"""One shared input checker for the public entry points of ``limits`` (and ``tracker``).

Every message says what was expected, what came, and what to do about it. Nothing here uses
``assert``: user input is validated with explicit ``ValueError`` / ``TypeError``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

__all__ = [
    "as_float_tensor",
    "check_finite",
    "check_last_dims",
    "check_rotation_matrix",
    "check_unit_quaternion",
    "flatten_batch",
]


def as_float_tensor(x: object, name: str, *, dtype: torch.dtype | None = None) -> torch.Tensor:
    """Return ``x`` as a floating-point tensor (float32 or float64), keeping its device.

    Numpy arrays and nested sequences are accepted and converted; integer and boolean inputs are
    refused, since a rotation given in integers is almost always a bug upstream.

    Raises:
        TypeError: ``x`` is not array-like, or its dtype is not floating point.
    """
    if isinstance(x, torch.Tensor):
        t = x
    elif isinstance(x, np.ndarray | np.generic | Sequence | float | int):
        try:
            t = torch.as_tensor(np.asarray(x))
        except (TypeError, ValueError) as err:
            raise TypeError(
                f"{name}: expected an array of numbers, got {type(x).__name__} ({err})"
            ) from None
    else:
        raise TypeError(f"{name}: expected a torch.Tensor or numpy array, got {type(x).__name__}")
    if not t.dtype.is_floating_point or t.dtype in (torch.float16, torch.bfloat16):
        raise TypeError(
            f"{name}: expected a float32 or float64 tensor, got dtype {t.dtype}; "
            f"convert it first, e.g. x.to(torch.float32)"
        )
    if dtype is not None:
        t = t.to(dtype)
    return t


def check_last_dims(t: torch.Tensor, name: str, dims: tuple[int, ...], meaning: str) -> None:
    """Require ``t.shape[-len(dims):] == dims`` (any leading batch dimensions)."""
    n = len(dims)
    if t.ndim < n or tuple(t.shape[-n:]) != dims:
        want = "(..., " + ", ".join(str(d) for d in dims) + ")"
        raise ValueError(f"{name}: expected shape {want} ({meaning}), got {tuple(t.shape)}")


def check_finite(t: torch.Tensor, name: str) -> None:
    """Refuse NaN or infinite entries, naming the first bad batch index."""
    bad = ~torch.isfinite(t)
    if bool(bad.any()):
        idx = tuple(int(i) for i in torch.nonzero(bad)[0].tolist())
        raise ValueError(
            f"{name}: expected finite values, got NaN/inf (first at index {idx}); "
            f"drop or fill missing samples before calling"
        )


def check_unit_quaternion(q: object, name: str = "q", *, atol: float | None = None) -> torch.Tensor:
    """Validate unit quaternions ``(..., 4)`` in the (w, x, y, z) convention.

    Args:
        q: quaternions, real part first, shape ``(..., 4)``.
        name: the argument's name, used in error messages.
        atol: allowed deviation of the norm from 1; defaults to ``1e-3`` in float32 and
            ``1e-6`` in float64 (loose enough for values read from text files).

    Returns:
        The quaternions as a floating-point tensor (unchanged values).

    Raises:
        TypeError: not floating point.
        ValueError: wrong shape, NaN, zero or non-unit quaternions.
    """
    t = as_float_tensor(q, name)
    check_last_dims(t, name, (4,), "quaternions (w, x, y, z)")
    check_finite(t, name)
    if atol is None:
        atol = 1e-3 if t.dtype == torch.float32 else 1e-6
    norm = torch.linalg.vector_norm(t, dim=-1)
    off = (norm - 1).abs()
    if t.numel() and bool((off > atol).any()):
        i = int(torch.argmax(off.reshape(-1)))
        worst = float(norm.reshape(-1)[i])
        hint = (
            "a zero quaternion is no rotation"
            if worst < 1e-6
            else "normalise with q / q.norm(dim=-1, keepdim=True)"
        )
        raise ValueError(
            f"{name}: expected unit quaternions (w, x, y, z), got norm {worst:.6g} at flat index {i}; {hint}"
        )
    return t


def check_rotation_matrix(m: object, name: str = "R", *, atol: float | None = None) -> torch.Tensor:
    """Validate rotation matrices ``(..., 3, 3)`` (orthonormal, determinant +1)."""
    t = as_float_tensor(m, name)
    check_last_dims(t, name, (3, 3), "rotation matrices")
    check_finite(t, name)
    if atol is None:
        atol = 1e-3 if t.dtype == torch.float32 else 1e-6
    if t.numel():
        eye = torch.eye(3, dtype=t.dtype, device=t.device)
        ortho = (t.transpose(-1, -2) @ t - eye).abs().amax(dim=(-1, -2))
        det = torch.linalg.det(t)
        if bool((ortho > atol).any()):
            raise ValueError(
                f"{name}: expected orthonormal rotation matrices, got |RᵀR − I| up to "
                f"{float(ortho.max()):.3g}; re-orthonormalise (e.g. via an SVD) before calling"
            )
        if bool((det < 0).any()):
            raise ValueError(
                f"{name}: expected proper rotations (det = +1), got a reflection (det = −1); "
                f"a left arm must be mirrored into the right-arm convention first"
            )
    return t


def flatten_batch(
    t: torch.Tensor, event_dims: int
) -> tuple[torch.Tensor, Callable[[torch.Tensor, int], torch.Tensor]]:
    """Flatten all leading batch dimensions of ``t`` into one.

    Args:
        t: tensor of shape ``(*batch, *event)`` with ``len(event) == event_dims``.
        event_dims: the number of trailing (per-element) dimensions.

    Returns:
        ``(flat, restore)``: ``flat`` has shape ``(prod(batch), *event)``; ``restore(y, k)`` reshapes
        a result ``y`` of shape ``(prod(batch), *event_out)`` with ``k = len(event_out)`` trailing
        dimensions back to ``(*batch, *event_out)``.

    Example:
        >>> x = torch.zeros(3, 4, 5, 4)
        >>> flat, restore = flatten_batch(x, 1)
        >>> flat.shape, restore(flat[:, 0], 0).shape
        (torch.Size([60, 4]), torch.Size([3, 4, 5]))
    """
    batch = t.shape[: t.ndim - event_dims]
    flat = t.reshape(-1, *t.shape[t.ndim - event_dims :])

    def restore(y: torch.Tensor, k: int) -> torch.Tensor:
        return y.reshape((*batch, *(y.shape[y.ndim - k :] if k else ())))

    return flat, restore
