"""Figures of a joint-limit model: slices of its valid set against a synthetic truth.

matplotlib is imported inside the functions (through :mod:`armtrack.plotting`), so importing
this module stays cheap.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from armtrack.limits.model import JointLimitModel

__all__ = ["PLOT_PLANES_DEG", "plot_limits_field"]

#: Planes of elevation (degrees) of the slices: abduction, flexion, cross-body, extension.
PLOT_PLANES_DEG = (0.0, 90.0, 180.0, -90.0)
_PLANE_NAMES = {0.0: "abduction", 90.0: "flexion", 180.0: "cross-body", -90.0: "extension"}


def plot_limits_field(
    model: JointLimitModel,
    subject_dir: str | Path,
    path: str | Path,
    *,
    planes_deg: tuple[float, ...] = PLOT_PLANES_DEG,
    plane_window_deg: float = 15.0,
) -> Path:
    """Slices of the model's valid set vs the truth, elevation × twist at planes of elevation.

    Each panel is one plane ``φ``: the model's valid set filled (blue), the truth's boundary (a
    black line) and the trial samples within ``plane_window_deg`` of ``φ`` (dots). Angles as in
    :mod:`armtrack.limits.synth.subject`. Returns ``path`` (a PNG, written atomically).
    """
    import torch

    from armtrack.limits.rotations import compose_swing_twist, decompose_swing_twist
    from armtrack.limits.synth import load_synthetic_subject
    from armtrack.limits.workflows import trial_quaternions
    from armtrack.plotting import pyplot, save_png

    plt = pyplot()

    files = load_synthetic_subject(subject_dir)
    q_trials, _ = trial_quaternions(model, Path(subject_dir))
    s_th, s_ph, s_tw = decompose_swing_twist(q_trials)
    th = torch.linspace(0.0, 180.0, 91, dtype=torch.float64)
    tw = torch.linspace(-180.0, 180.0, 145, dtype=torch.float64)
    g_th, g_tw = torch.meshgrid(th, tw, indexing="ij")
    fig, axes = plt.subplots(1, len(planes_deg), figsize=(4.2 * len(planes_deg), 4.4), sharey=True)
    axes = list(axes) if len(planes_deg) > 1 else [axes]
    for ax, ph in zip(axes, planes_deg, strict=True):
        q = compose_swing_twist(g_th, torch.full_like(g_th, ph), g_tw)
        inside = model.contains(q).to(torch.float64).numpy()
        truth = files.subject.contains(q).to(torch.float64).numpy()
        ext = (tw[0].item(), tw[-1].item(), th[0].item(), th[-1].item())
        ax.imshow(
            inside,
            origin="lower",
            extent=ext,
            aspect="auto",
            cmap="Blues",
            vmin=0.0,
            vmax=1.6,
            interpolation="nearest",
        )
        ax.contour(g_tw.numpy(), g_th.numpy(), truth, levels=[0.5], colors="black", linewidths=1.2)
        d = torch.remainder(s_ph - ph + 180.0, 360.0) - 180.0
        near = d.abs() <= plane_window_deg
        ax.scatter(s_tw[near].numpy(), s_th[near].numpy(), s=2, c="tab:orange", alpha=0.5, lw=0)
        ax.set_title(
            f"plane {ph:+.0f}° ({_PLANE_NAMES.get(ph, '')}), {int(near.sum())} samples", fontsize=9
        )
        ax.set_xlabel("twist τ (°, > 0 external)")
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
    axes[0].set_ylabel("elevation θ (°)")
    fig.suptitle(
        f"fitted valid set (blue, {model.method}, {model.blobs.n_primitives} primitives) vs truth "
        f"(black line); trial samples within ±{plane_window_deg:g}° of the plane (orange)",
        fontsize=10,
    )
    fig.tight_layout()
    return save_png(fig, path, dpi=110, tight=False)
