"""The figures of a sweep's table: the distribution of each headline metric per controller, and,
where two fields were varied, a heatmap per controller of a metric's median over them."""

from __future__ import annotations

import statistics
from pathlib import Path

HEATMAP_METRIC = "force_rms_n"
DISTRIBUTION_METRICS = ("force_rms_n", "force_peak_n", "force_above_safe_share")


def varied_columns(rows: list[dict]) -> list[str]:
    columns = []
    for row in rows:
        for name in row:
            if name.startswith("vary.") and name not in columns:
                columns.append(name)
    return columns


def write_sweep_figures(rows: list[dict], folder: Path, force_safe_n: float | None = None) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    ok = [r for r in rows if r.get("outcome") in ("ok", "stopped")]
    controllers = sorted({r["controller"] for r in ok})
    files = []
    if not ok:
        return files
    fig, axes = plt.subplots(1, len(DISTRIBUTION_METRICS), figsize=(4.2 * len(DISTRIBUTION_METRICS), 3.4))
    for ax, metric in zip(axes, DISTRIBUTION_METRICS):
        data = [[r[metric] for r in ok if r["controller"] == c and isinstance(r.get(metric), (int, float))]
                for c in controllers]
        ax.boxplot(data, tick_labels=controllers, showfliers=True)
        ax.set_title(metric, fontsize=9)
        if metric.startswith("force") and metric.endswith("_n") and force_safe_n is not None:
            ax.axhline(force_safe_n, color="tab:red", lw=0.8, ls="--", label=f"safe band {force_safe_n:g} N")
            ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.suptitle(f"sweep: {len(ok)} sessions, distributions per controller", fontsize=10)
    fig.tight_layout()
    path = folder / "distributions.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    files.append(path)
    varied = varied_columns(ok)
    if len(varied) >= 2:
        x_name, y_name = varied[0], varied[1]
        xs = sorted({r[x_name] for r in ok})
        ys = sorted({r[y_name] for r in ok})
        fig, axes = plt.subplots(1, len(controllers), figsize=(4.4 * len(controllers), 3.6), squeeze=False)
        for ax, c in zip(axes[0], controllers):
            grid = [[float("nan")] * len(xs) for _ in ys]
            for j, y in enumerate(ys):
                for i, x in enumerate(xs):
                    values = [r[HEATMAP_METRIC] for r in ok if r["controller"] == c and r[x_name] == x and r[y_name] == y
                              and isinstance(r.get(HEATMAP_METRIC), (int, float))]
                    if values:
                        grid[j][i] = statistics.median(values)
            image = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis")
            ax.set_xticks(range(len(xs)), [f"{x:g}" if isinstance(x, (int, float)) else str(x) for x in xs], fontsize=7)
            ax.set_yticks(range(len(ys)), [f"{y:g}" if isinstance(y, (int, float)) else str(y) for y in ys], fontsize=7)
            ax.set_xlabel(x_name.removeprefix("vary."), fontsize=8)
            ax.set_ylabel(y_name.removeprefix("vary."), fontsize=8)
            ax.set_title(f"{c}: median {HEATMAP_METRIC}", fontsize=9)
            fig.colorbar(image, ax=ax)
        fig.tight_layout()
        path = folder / f"heatmap_{HEATMAP_METRIC}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files.append(path)
    return files
