"""`--plot FILE.png`: the paper's Fig. 6 from a run, with matplotlib (the `baseline` extra)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from storage.evaluation.features import TABLE_NAMES, EvaluationError
from storage.evaluation.protocols import MODEL_NAMES, Results

COLOURS = {
    "random": "#999999",
    "rf": "#0072B2",
    "mlp": "#E69F00",
    "gnn": "#009E73",  # Okabe-Ito
    "transformer": "#D55E00",
}


def plot_fig6(results: Results, path: Path, *, feature_set: str | None = None) -> Path:
    """F1 per model, per question, 5 classes and binary side by side, with error bars (standard
    errors over folds for leave-one-participant-out; std over seeds for the annotation split)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise EvaluationError(
            "--plot needs matplotlib: pip install 'sean-together[baseline]'"
        ) from exc
    c = results.config
    if c.protocol == "transfer":
        raise EvaluationError(
            "--plot draws Fig. 6 (--protocol lopo) or the annotation split's "
            "scores; the transfer protocol is a table"
        )
    feature_set = feature_set or c.feature_sets[-1]
    models = [m for m in c.models if results.has(m, feature_set)]
    questions = list(dict.fromkeys(r.question for r in results.runs))
    spread = "standard error over folds" if c.protocol == "lopo" else "std over seeds"
    fig, axes = plt.subplots(1, 2, figsize=(7.2, 3.0), sharey=True, dpi=200)
    width = 0.8 / len(models)
    x = np.arange(len(questions))
    for ax, (title, metric) in zip(axes, (("Multiclass", "f1"), ("Binary", "binary_f1"))):
        for i, model in enumerate(models):
            cells = [results.cell(q, model, feature_set, metric) for q in questions]
            means = [cell.mean for cell in cells]
            errors = [0 if np.isnan(cell.error) else cell.error for cell in cells]
            ax.bar(
                x + (i - (len(models) - 1) / 2) * width,
                means,
                width * 0.92,
                yerr=errors,
                capsize=2,
                color=COLOURS[model],
                label=MODEL_NAMES[model],
                error_kw={"elinewidth": 0.8, "capthick": 0.8},
            )
        ax.set_title(title, fontsize=10)
        ax.set_xticks(x, [q.capitalize() for q in questions], fontsize=9)
        ax.set_ylim(0, 1)
        ax.yaxis.grid(True, linewidth=0.4, alpha=0.6)
        ax.set_axisbelow(True)
        for side in ("top", "right"):
            ax.spines[side].set_visible(False)
        ax.tick_params(axis="y", labelsize=8)
    axes[0].set_ylabel("$F_1$-Score", fontsize=9)
    axes[1].legend(fontsize=8, frameon=False, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    n = len(results.splits[""]) if c.protocol == "lopo" else c.seeds
    what = "folds" if c.protocol == "lopo" else "seeds"
    fig.suptitle(
        f"{TABLE_NAMES[feature_set]} features, "
        f"{'leave one participant out' if c.protocol == 'lopo' else 'annotation split'}"
        f" ({n} {what}); error bars: {spread}",
        fontsize=9,
    )
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, format="png", bbox_inches="tight")
    plt.close(fig)
    return path
