"""Figures people look at: top views of trajectories and devkit error per segment length. Files written atomically."""
from __future__ import annotations

import io
from pathlib import Path

from hybrid_vio.io_utils import atomic_write
from hybrid_vio.trajectory import Trajectory


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def check_plot_path(path: str | Path, what: str = "--plot") -> Path:
    """Refuse, before any work, a figure path whose extension matplotlib cannot write or whose folder cannot be
    written (an empty extension is written as PNG)."""
    from matplotlib.figure import Figure

    from hybrid_vio.errors import HybridVioError
    from hybrid_vio.io_utils import check_output_file
    path = check_output_file(path, what)
    kinds = Figure().canvas.get_supported_filetypes()
    suffix = path.suffix.lstrip(".").lower()
    if suffix and suffix not in kinds:
        raise HybridVioError(f"{what}: cannot write a figure as .{suffix}; use one of "
                             f"{', '.join('.' + k for k in sorted(kinds))}", path=path)
    return path


def save_figure(fig, path: str | Path) -> None:
    buffer = io.BytesIO()
    fig.savefig(buffer, format=Path(path).suffix.lstrip(".") or "png", dpi=120, bbox_inches="tight")
    with atomic_write(path, "wb") as handle:
        handle.write(buffer.getvalue())


def plot_top_view(ax, trajectories: dict[str, Trajectory], vertical_axis: int, colors: dict | None = None) -> None:
    """Draw each trajectory's positions on the plane normal to vertical_axis (1: KITTI camera y-down world); colors:
    {label: matplotlib colour} (default: the colour cycle)."""
    a, b = [i for i in range(3) if i != vertical_axis]
    names = "xyz"
    for label, traj in trajectories.items():
        style = {"color": "black", "linewidth": 2.0} if label.lower().startswith("ground") else \
            {"linewidth": 1.2, "color": (colors or {}).get(label)}
        ax.plot(traj.positions[:, a], traj.positions[:, b], label=label, **style)
    ax.set_xlabel(f"{names[a]} [m]")
    ax.set_ylabel(f"{names[b]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    ax.grid(True, alpha=0.3)


def plot_errors_per_length(ax_t, ax_r, per_length: dict[str, dict], label: str, color=None) -> None:
    """per_length: {length_m: {"t_rel_pct", "r_rel_deg_per_100m"}} (KittiSegmentErrors.per_length()); color: a
    matplotlib colour (default: the colour cycle's next)."""
    lengths = sorted(float(k) for k in per_length)
    for ax, key in ((ax_t, "t_rel_pct"), (ax_r, "r_rel_deg_per_100m")):
        ax.plot(lengths, [per_length[_key(per_length, L)][key] for L in lengths], "o-", label=label, color=color)
    ax_t.set_xlabel("segment length [m]")
    ax_t.set_ylabel("translation error [%]")
    ax_r.set_xlabel("segment length [m]")
    ax_r.set_ylabel("rotation error [deg/100 m]")
    for ax in (ax_t, ax_r):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)


def _key(mapping: dict, length: float):
    for k in mapping:
        if float(k) == length:
            return k
    raise KeyError(length)


def evaluation_figure(path: str | Path, gt: Trajectory, estimates: dict[str, Trajectory],
                      per_length: dict[str, dict], vertical_axis: int, title: str = "") -> None:
    """Top view of truth and estimates, and devkit error per segment length of each estimate."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(16, 5))
    colors = {label: f"C{i}" for i, label in enumerate(estimates)}  # the same in every panel
    plot_top_view(axes[0], {"ground truth": gt, **estimates}, vertical_axis, colors)
    for label, errors in per_length.items():
        if errors:
            plot_errors_per_length(axes[1], axes[2], errors, label, colors.get(label))
    if title:
        fig.suptitle(title)
    save_figure(fig, path)
    plt.close(fig)

