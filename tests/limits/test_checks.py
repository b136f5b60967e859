"""``armtrack.checks``: every error path of the shared input checker, and ``flatten_batch``."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from armtrack import checks as _checks
from armtrack.checks import (
    as_float_tensor,
    check_finite,
    check_last_dims,
    check_rotation_matrix,
    check_unit_quaternion,
    flatten_batch,
)
from armtrack.limits.rotations import matrix_to_quaternion, quaternion_multiply, random_quaternion

# ---------------------------------------------------------------- as_float_tensor


@pytest.mark.parametrize(
    "bad",
    [
        torch.tensor([1, 0, 0, 0]),
        torch.tensor([1, 0, 0, 0], dtype=torch.int32),
        torch.tensor([True, False]),
        torch.tensor([1.0, 0.0], dtype=torch.float16),
        torch.tensor([1.0, 0.0], dtype=torch.bfloat16),
        np.array([1, 0, 0, 0]),
        [1, 0, 0, 0],
        3,
    ],
    ids=["int64", "int32", "bool", "float16", "bfloat16", "numpy-int", "list-int", "python-int"],
)
def test_as_float_tensor_refuses_non_float_naming_the_dtype(bad: object) -> None:
    with pytest.raises(
        TypeError, match=r"q: expected a float32 or float64 tensor, got dtype torch\.\w+"
    ):
        as_float_tensor(bad, "q")


@pytest.mark.parametrize(
    "bad", [object(), {"w": 1.0}, None, ["a", "b"]], ids=["object", "dict", "none", "strings"]
)
def test_as_float_tensor_refuses_non_arrays(bad: object) -> None:
    with pytest.raises(TypeError, match=r"^q: expected"):
        as_float_tensor(bad, "q")


def test_as_float_tensor_accepts_and_keeps(dtype: torch.dtype) -> None:
    t = torch.zeros(2, 4, dtype=dtype)
    assert as_float_tensor(t, "q") is t, "a float tensor passes through unchanged (no copy)"
    assert as_float_tensor(np.zeros(3), "v").dtype == torch.float64
    assert as_float_tensor([[0.5, 1.0]], "v").shape == (1, 2)
    assert as_float_tensor(2.5, "v").shape == ()
    assert as_float_tensor(t, "q", dtype=torch.float64).dtype == torch.float64


# ---------------------------------------------------------------- check_last_dims / check_finite


@pytest.mark.parametrize(
    ("shape", "dims"),
    [((4, 3), (4,)), ((), (4,)), ((3,), (3, 3)), ((2, 3, 4), (3, 3)), ((5,), (4,))],
)
def test_check_last_dims_wrong_shape(shape: tuple[int, ...], dims: tuple[int, ...]) -> None:
    want = "(..., " + ", ".join(map(str, dims)) + ")"
    with pytest.raises(
        ValueError,
        match=rf"x: expected shape {re.escape(want)} \(things\), got {re.escape(str(shape))}",
    ):
        check_last_dims(torch.zeros(shape), "x", dims, "things")


@pytest.mark.parametrize(
    "shape", [(4,), (7, 4), (3, 4, 5, 4), (0, 4)], ids=["scalar", "7", "3x4x5", "empty"]
)
def test_check_last_dims_accepts_any_batch(shape: tuple[int, ...]) -> None:
    check_last_dims(torch.zeros(shape), "q", (4,), "quaternions")


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
def test_check_finite_names_the_index(bad: float, dtype: torch.dtype) -> None:
    t = torch.zeros(3, 4, 5, 4, dtype=dtype)
    t[2, 1, 3, 0] = bad
    t[2, 3, 0, 1] = bad  # a later one: the first is named
    with pytest.raises(
        ValueError,
        match=r"q: expected finite values, got NaN/inf \(first at index \(2, 1, 3, 0\)\)",
    ):
        check_finite(t, "q")
    check_finite(torch.zeros(0, 4, dtype=dtype), "q")  # empty is fine


# ---------------------------------------------------------------- check_unit_quaternion


def test_check_unit_quaternion_accepts(dtype: torch.dtype) -> None:
    q = random_quaternion(3, 4, generator=torch.Generator().manual_seed(0), dtype=dtype)
    out = check_unit_quaternion(q)
    assert torch.equal(out, q) and out.dtype == dtype
    check_unit_quaternion(torch.zeros(0, 4, dtype=dtype))
    loose = 1e-3 if dtype == torch.float32 else 1e-6
    check_unit_quaternion(q * (1 + 0.5 * loose))  # within the text-file tolerance


def test_check_unit_quaternion_non_unit_names_norm_and_index(dtype: torch.dtype) -> None:
    q = random_quaternion(6, generator=torch.Generator().manual_seed(1), dtype=dtype)
    q[4] *= 2.0
    with pytest.raises(
        ValueError,
        match=r"q: expected unit quaternions \(w, x, y, z\), got norm 2 at flat index 4; normalise",
    ):
        check_unit_quaternion(q)


def test_check_unit_quaternion_zero(dtype: torch.dtype) -> None:
    q = random_quaternion(3, generator=torch.Generator().manual_seed(2), dtype=dtype)
    q[1] = 0.0
    with pytest.raises(
        ValueError, match=r"got norm 0 at flat index 1; a zero quaternion is no rotation"
    ):
        check_unit_quaternion(q, "pose")
    with pytest.raises(ValueError, match=r"^pose: "):
        check_unit_quaternion(q, "pose")


def test_check_unit_quaternion_custom_atol() -> None:
    q = torch.tensor([1.01, 0.0, 0.0, 0.0], dtype=torch.float64)
    check_unit_quaternion(q, atol=0.02)
    with pytest.raises(ValueError, match=r"norm 1\.01"):
        check_unit_quaternion(q, atol=0.005)


@pytest.mark.parametrize(
    ("bad", "err", "pattern"),
    [
        (torch.tensor([1, 0, 0, 0]), TypeError, "dtype torch.int64"),
        (
            torch.zeros(2, 3),
            ValueError,
            r"expected shape \(\.\.\., 4\) \(quaternions \(w, x, y, z\)\), got \(2, 3\)",
        ),
        (
            torch.tensor([[1.0, 0, 0, 0], [math.nan, 0, 0, 0]]),
            ValueError,
            r"first at index \(1, 0\)",
        ),
    ],
    ids=["int", "shape", "nan"],
)
def test_check_unit_quaternion_other_errors(bad: torch.Tensor, err: type, pattern: str) -> None:
    with pytest.raises(err, match=pattern):
        check_unit_quaternion(bad)


# ---------------------------------------------------------------- check_rotation_matrix


def test_check_rotation_matrix_accepts(dtype: torch.dtype) -> None:
    from armtrack.limits.rotations import quaternion_to_matrix

    m = quaternion_to_matrix(
        random_quaternion(3, 4, 5, generator=torch.Generator().manual_seed(3), dtype=dtype)
    )
    assert torch.equal(check_rotation_matrix(m), m)
    check_rotation_matrix(torch.zeros(0, 3, 3, dtype=dtype))


@pytest.mark.parametrize(
    "reflection",
    [
        torch.diag(torch.tensor([1.0, 1.0, -1.0])),
        -torch.eye(3),
        torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
    ],
    ids=["mirror-z", "point-inversion", "swap-xy"],
)
def test_check_rotation_matrix_refuses_reflections(
    reflection: torch.Tensor, dtype: torch.dtype
) -> None:
    m = torch.eye(3, dtype=dtype).repeat(4, 1, 1)
    m[2] = reflection.to(dtype)
    with pytest.raises(
        ValueError, match=r"R: expected proper rotations \(det = \+1\), got a reflection"
    ):
        check_rotation_matrix(m)


def test_check_rotation_matrix_refuses_non_orthonormal(dtype: torch.dtype) -> None:
    m = torch.eye(3, dtype=dtype).repeat(2, 1, 1)
    m[1, 0, 1] = 0.1
    with pytest.raises(
        ValueError, match=r"M: expected orthonormal rotation matrices, got \|RᵀR − I\| up to 0\.1"
    ):
        check_rotation_matrix(m, "M")
    with pytest.raises(ValueError, match="orthonormal"):
        check_rotation_matrix(2 * torch.eye(3, dtype=dtype))


@pytest.mark.parametrize(
    ("bad", "err", "pattern"),
    [
        (torch.eye(3, dtype=torch.int64), TypeError, "dtype torch.int64"),
        (
            torch.zeros(3, 4),
            ValueError,
            r"expected shape \(\.\.\., 3, 3\) \(rotation matrices\), got \(3, 4\)",
        ),
        (torch.full((2, 3, 3), math.nan), ValueError, r"first at index \(0, 0, 0\)"),
    ],
    ids=["int", "shape", "nan"],
)
def test_check_rotation_matrix_other_errors(bad: torch.Tensor, err: type, pattern: str) -> None:
    with pytest.raises(err, match=pattern):
        check_rotation_matrix(bad)


# ---------------------------------------------------------------- public entry points use the checker


@pytest.mark.parametrize(
    ("call", "err", "pattern"),
    [
        (
            lambda: matrix_to_quaternion(torch.eye(3, dtype=torch.int64)),
            TypeError,
            "m: .*dtype torch.int64",
        ),
        (
            lambda: matrix_to_quaternion(torch.zeros(4, 4)),
            ValueError,
            r"m: expected shape \(\.\.\., 3, 3\)",
        ),
        (
            lambda: matrix_to_quaternion(torch.full((3, 3), math.nan)),
            ValueError,
            r"m: expected finite",
        ),
        (
            lambda: quaternion_multiply(torch.zeros(4), torch.zeros(3)),
            ValueError,
            r"b: expected shape \(\.\.\., 4\)",
        ),
        (
            lambda: quaternion_multiply(torch.tensor([1, 0, 0, 0]), torch.zeros(4)),
            TypeError,
            "a: .*int64",
        ),
    ],
    ids=["m-int", "m-shape", "m-nan", "b-shape", "a-int"],
)
def test_entry_points_raise_checker_errors(call: object, err: type, pattern: str) -> None:
    with pytest.raises(err, match=pattern):
        call()  # type: ignore[operator]


def test_no_assert_in_checker() -> None:
    """User input is validated with exceptions, never ``assert`` (stripped under ``python -O``)."""
    import inspect

    src = inspect.getsource(_checks)
    assert "\n    assert " not in src and "\n        assert " not in src


# ---------------------------------------------------------------- flatten_batch


@given(
    batch=st.lists(st.integers(0, 4), min_size=0, max_size=3),
    event=st.lists(st.integers(1, 4), min_size=0, max_size=2),
    out_event=st.lists(st.integers(1, 3), min_size=0, max_size=2),
)
def test_flatten_batch_restore_round_trip(
    batch: list[int], event: list[int], out_event: list[int]
) -> None:
    t = torch.arange(math.prod(batch) * math.prod(event), dtype=torch.float64).reshape(
        (*batch, *event)
    )
    flat, restore = flatten_batch(t, len(event))
    assert flat.shape == (math.prod(batch), *event)
    assert torch.equal(restore(flat, len(event)), t), "restore(flat) == t"
    y = torch.zeros(math.prod(batch), *out_event)
    assert restore(y, len(out_event)).shape == (*batch, *out_event)


@pytest.mark.parametrize("shape", [(), (5,), (3, 4, 5)], ids=["scalar", "5", "3x4x5"])
def test_flatten_batch_shapes(shape: tuple[int, ...]) -> None:
    q = random_quaternion(*shape, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    flat, restore = flatten_batch(q, 1)
    assert flat.shape == (math.prod(shape), 4)
    assert torch.equal(restore(flat, 1), q)
    assert restore(flat[:, 0], 0).shape == shape
    assert restore(flat[:, :3].unsqueeze(-1).expand(-1, 3, 3), 2).shape == (*shape, 3, 3)
