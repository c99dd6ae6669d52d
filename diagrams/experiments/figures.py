"""A figure of a few generated clouds coloured by class (docs/figures/clouds.png for the README).

Run ``python -m lapclip.diagrams.experiments.figures [--out PATH] [--seed S]``: generates 3 synthetic
and 1 phantom sample in memory (the same code as ``lapclip generate``) and draws each as seen from
its camera (C's x right, y down), coloured with the shared class palette. :func:`plot_cloud` (one cloud
on an axis, as its camera sees it) and :func:`save_figure` (a PNG at 90 dpi) serve the other figures of
lapclip.diagrams.experiments too.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

DEFAULT_OUT = Path(__file__).resolve().parents[2] / "docs" / "figures" / "clouds.png"


def plot_cloud(ax, points: np.ndarray, colours: np.ndarray, title: str, size: float, fontsize: float) -> None:
    """Scatter a cloud (N, 3) in its camera frame C on a matplotlib axis as the camera sees it (x right,
    y down; far points first, near ones on top), each point in its (N, 3) RGB colour, without ticks."""
    order = np.argsort(-points[:, 2])
    ax.scatter(points[order, 0], -points[order, 1], s=size, c=colours[order], linewidths=0)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=fontsize)


def save_figure(fig, out) -> Path:
    """Write a matplotlib figure as a PNG at 90 dpi (its folder created) and close it; returns the path."""
    import matplotlib.pyplot as plt

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def draw_clouds(samples: list[dict], titles: list[str], out: Path) -> Path:
    """Scatter each sample's points (image view from its camera) coloured by class; writes a PNG."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    from lapclip.systems.types import CLASS_NAMES
    from lapclip.systems.viz.common import CLASS_COLORS_RGB

    fig, axes = plt.subplots(1, len(samples), figsize=(3.2 * len(samples), 3.3), dpi=90)
    for ax, d, title in zip(np.atleast_1d(axes), samples, titles):
        p, lab = d["points"], d["labels"]
        plot_cloud(ax, p, CLASS_COLORS_RGB[lab], f"{title}\n{len(p)} points", 1.5, 8)
    handles = [Patch(color=CLASS_COLORS_RGB[c], label=CLASS_NAMES[c]) for c in range(len(CLASS_NAMES))]
    fig.legend(handles=handles, loc="lower center", ncol=7, fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    return save_figure(fig, out)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    from lapclip.diagrams.experiments.generate import SampleGenerator
    syn = SampleGenerator("synthetic")
    samples = [syn.make(args.seed, i) for i in range(3)]
    samples.append(SampleGenerator("phantom").make(args.seed, 0))
    titles = ["synthetic 0", "synthetic 1", "synthetic 2", "phantom (bench camera)"]
    print(draw_clouds(samples, titles, args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
