"""Figures of a joint-limit model: slices of its valid set against a synthetic truth.

matplotlib is imported inside the functions (through :mod:`armtrack.plotting`), so importing
this module stays cheap.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

    from armtrack.limits.model import JointLimitModel

__all__ = ["PLOT_PLANES_DEG", "plot_limits_field", "plot_slices"]

#: Planes of elevation (degrees) of the slices: abduction, flexion, cross-body, extension.
PLOT_PLANES_DEG = (0.0, 90.0, 180.0, -90.0)
_PLANE_NAMES = {0.0: "abduction", 90.0: "flexion", 180.0: "cross-body", -90.0: "extension"}


def plot_slices(
    model: JointLimitModel,
    path: str | Path,
    samples: torch.Tensor,
    groups: Sequence[tuple[torch.Tensor, str]],
    *,
    planes_deg: Sequence[float] = PLOT_PLANES_DEG,
    plane_window_deg: float = 15.0,
    title: str,
    truth: Callable[[torch.Tensor], torch.Tensor] | None = None,
    count: Callable[[torch.Tensor, Sequence[torch.Tensor]], str] | None = None,
    dot_size: float = 2.0,
    dot_alpha: float = 0.5,
) -> Path:
    """Slices of ``model``'s valid set (blue), elevation θ × twist τ at planes of elevation φ,
    with ``samples`` ``(n, 4)`` (w, x, y, z) within ``plane_window_deg`` of each plane as dots.

    Args:
        groups: ``(mask (n,), colour)`` pairs: which samples to draw in which colour.
        truth: optional ``q -> bool`` of a true valid set, drawn as its black outline.
        count: optional ``(near, [near & mask …]) -> str`` for each panel's title.

    Returns ``path`` (a PNG, written atomically). Angles as in :mod:`armtrack.limits.rotations`.
    """
    import torch

    from armtrack.limits.rotations import compose_swing_twist, decompose_swing_twist
    from armtrack.plotting import pyplot, save_png

    plt = pyplot()
    s_th, s_ph, s_tw = decompose_swing_twist(samples)
    th = torch.linspace(0.0, 180.0, 91, dtype=torch.float64)
    tw = torch.linspace(-180.0, 180.0, 145, dtype=torch.float64)
    g_th, g_tw = torch.meshgrid(th, tw, indexing="ij")
    ext = (tw[0].item(), tw[-1].item(), th[0].item(), th[-1].item())
    fig, axes = plt.subplots(1, len(planes_deg), figsize=(4.2 * len(planes_deg), 4.4), sharey=True)
    axes = list(axes) if len(planes_deg) > 1 else [axes]
    for ax, ph in zip(axes, planes_deg, strict=True):
        q = compose_swing_twist(g_th, torch.full_like(g_th, ph), g_tw)
        ax.imshow(
            model.contains(q).to(torch.float64).numpy(),
            origin="lower",
            extent=ext,
            aspect="auto",
            cmap="Blues",
            vmin=0.0,
            vmax=1.6,
            interpolation="nearest",
        )
        if truth is not None:
            inside = truth(q).to(torch.float64).numpy()
            ax.contour(
                g_tw.numpy(), g_th.numpy(), inside, levels=[0.5], colors="black", linewidths=1.2
            )
        d = torch.remainder(s_ph - ph + 180.0, 360.0) - 180.0
        near = d.abs() <= plane_window_deg
        sel = [near & m.to(torch.bool) for m, _ in groups]
        for s, (_, colour) in zip(sel, groups, strict=True):
            ax.scatter(
                s_tw[s].numpy(), s_th[s].numpy(), s=dot_size, c=colour, alpha=dot_alpha, lw=0
            )
        what = count(near, sel) if count is not None else f"{int(near.sum())} samples"
        ax.set_title(f"plane {ph:+.0f}° ({_PLANE_NAMES.get(ph, '')}){what}", fontsize=9)
        ax.set_xlabel("twist τ (°, > 0 external)")
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
    axes[0].set_ylabel("elevation θ (°)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_png(fig, path, dpi=110, tight=False)


def plot_limits_field(
    model: JointLimitModel,
    subject_dir: str | Path,
    path: str | Path,
    *,
    planes_deg: tuple[float, ...] = PLOT_PLANES_DEG,
    plane_window_deg: float = 15.0,
) -> Path:
    """Slices of the model's valid set vs the truth (:func:`plot_slices`): the truth's boundary
    as a black line and the trial samples within ``plane_window_deg`` of each plane (orange)."""
    import torch

    from armtrack.limits.synth import load_synthetic_subject
    from armtrack.limits.workflows import trial_quaternions

    files = load_synthetic_subject(subject_dir)
    q_trials, _ = trial_quaternions(model, Path(subject_dir))
    return plot_slices(
        model,
        path,
        q_trials,
        [(torch.ones(q_trials.shape[0], dtype=torch.bool), "tab:orange")],
        planes_deg=planes_deg,
        plane_window_deg=plane_window_deg,
        truth=files.subject.contains,
        count=lambda near, _: f", {int(near.sum())} samples",
        title=(
            f"fitted valid set (blue, {model.method}, {model.blobs.n_primitives} primitives) vs "
            f"truth (black line); trial samples within ±{plane_window_deg:g}° of the plane (orange)"
        ),
    )
