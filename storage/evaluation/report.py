"""The results as the paper shows them: Table 1, Fig. 6 (a table, and a figure with --plot) and
Table 3; and as JSON, with every number and what it came from."""

from __future__ import annotations

import math

from storage.evaluation.features import FEATURE_SETS, TABLE_NAMES
from storage.evaluation.protocols import FOREST_TREES, MODEL_NAMES, Results

QUESTION_NAMES = {"competence": "Competence", "surprise": "Surprise", "intention": "Intention"}


def _q(question: str) -> str:
    return QUESTION_NAMES.get(question, question)


def _fmt(cell) -> str:
    if not cell.values or math.isnan(cell.mean):
        return "-"
    error = cell.error
    return f"{cell.mean:.2f} ± {error:.2f}" if not math.isnan(error) else f"{cell.mean:.2f}"


def _header(results: Results) -> list[str]:
    c, d = results.config, results.dataset
    which = {"vr": "VR ", "real": "real-world "}.get(d["mode"], "")
    data = (
        f"{len(d['participants'])} participants, {d['labelled_samples']} labelled "
        f"{which}samples ({d['path']}, manifest sha256 {d['manifest_sha256'][:12]})."
    )
    lines = [data]
    models = ", ".join(f"{MODEL_NAMES[m]} {m}" for m in c.models)
    lines.append(
        f"Models: {models}. R draws from the training labels; RF has {FOREST_TREES} "
        f"trees grown until leaves have fewer than 2 samples; F1 is macro-averaged."
    )
    if results.occupancy is not None:
        sets = [TABLE_NAMES[s] for s in c.feature_sets if "occupancy" in FEATURE_SETS[s]]
        lines.append(f"Occupancy ({', '.join(sets)}): {results.occupancy.description}.")
    lines += [f"Note: {n}." for n in results.notes]
    return lines


def table1(results: Results) -> str:
    """The paper's Table 1 layout: per question, a row per model; F1, accuracy and MAE columns,
    each for the feature sets; then the binary F1 and accuracy the same way."""
    c = results.config
    split = results.splits[""][0]
    sets, names = c.feature_sets, [TABLE_NAMES[s] for s in c.feature_sets]
    width = max(13, max(len(n) for n in names) + 2)
    title = (
        f"Table 1 protocol (annotation split): a test set of {len(split['test_samples'])} "
        f"samples, one before and one after a behaviour change per participant; "
        f"{split['train']} training and {split['validation']} validation samples; "
        f"mean ± std over {c.seeds} seed{'s' if c.seeds != 1 else ''}."
    )
    lines = [title]
    lines += _header(results)

    def block(title: str, metrics: list[tuple[str, str]]) -> list[str]:
        out = ["", title]
        head1 = " " * 16 + "".join(f"{label:^{width * len(sets) + 1}}" for label, _ in metrics)
        head2 = " " * 16 + "".join(" " + "".join(f"{n:>{width}}" for n in names) for _ in metrics)
        out += [head1.rstrip(), head2.rstrip()]
        rule = "-" * len(head2)
        for question in c.questions or _questions(results):
            out.append(rule)
            for i, model in enumerate(c.models):
                label = (_q(question) if i == 0 else "").ljust(12) + MODEL_NAMES[model].rjust(3)
                cells = "".join(
                    " "
                    + "".join(
                        f"{_fmt(results.cell(question, model, s, metric)):>{width}}" for s in sets
                    )
                    for _, metric in metrics
                )
                out.append(label + " " + cells)
        out.append(rule)
        return out

    lines += block(
        "5-class",
        [("F1-Score ↑", "f1"), ("Accuracy ↑", "accuracy"), ("Mean Absolute Error ↓", "mae")],
    )
    lines += block(
        "Binary (low vs medium-to-high, by the study's low_ratings)",
        [("F1-Score ↑", "binary_f1"), ("Accuracy ↑", "binary_accuracy")],
    )
    if "gnn" in c.models and "facial" in sets:
        lines.append(
            "(-: the GNN needs the people around the robot, which Facial does not have; "
            "the paper's Table 1 leaves these cells empty too.)"
        )
    return "\n".join(lines)


def _questions(results: Results) -> list[str]:
    return list(dict.fromkeys(r.question for r in results.runs))


def fig6(results: Results) -> str:
    """Fig. 6 as a table: per question and model, the F1 on 5 classes and on the binary labels,
    mean ± standard error over the leave-one-participant-out folds."""
    c = results.config
    folds = len(results.splits[""])
    lines = [
        f"Fig. 6 protocol (leave one participant out): {folds} folds, each testing on one "
        f"participant with the others split 80/20 into training and validation; "
        f"mean ± standard error over folds"
        + (f" (each fold the mean of {c.seeds} seeds)" if c.seeds > 1 else "")
        + "."
    ]
    lines += _header(results)
    for s in c.feature_sets:
        head = f"{'':16}" + "".join(
            f"{h:>15}" for h in ("Multiclass F1", "Binary F1", "Accuracy", "MAE")
        )
        lines += ["", f"Features: {TABLE_NAMES[s]}", head]
        for question in c.questions or _questions(results):
            lines.append("-" * 76)
            for i, model in enumerate(c.models):
                if not results.has(model, s):
                    continue
                label = (_q(question) if i == 0 else "").ljust(12) + MODEL_NAMES[model].rjust(4)
                lines.append(
                    label
                    + "".join(
                        f"{_fmt(results.cell(question, model, s, m)):>15}"
                        for m in ("f1", "binary_f1", "accuracy", "mae")
                    )
                )
        lines.append("-" * 76)
    return "\n".join(lines)


def table3(results: Results) -> str:
    """The paper's Table 3 layout: F1 (mean ± std over the test participants) for multi-class and
    binary, per question and model, for VR->VR, VR->Real and Real->Real."""
    c = results.config
    directions = list(results.splits)
    counts = ", ".join(f"{d} {len(results.splits[d])} folds" for d in directions)
    title = (
        "Table 3 protocol (transfer by meta/mode), Nav. features: VR→VR and Real→Real "
        "leave one participant out within the mode; VR→Real trains on all VR data and "
        f"tests on each real-world participant ({counts}); F1 mean ± std over the test "
        "participants."
    )
    lines = [title]
    lines += _header(results)
    width = 16
    head = f"{'':20}" + "".join(f"{d:>{width}}" for d in directions)
    for title, metric in (("Multi-cls", "f1"), ("Binary", "binary_f1")):
        lines += ["", title, head]
        for question in c.questions or _questions(results):
            lines.append("-" * len(head))
            for i, model in enumerate(c.models):
                label = (_q(question) if i == 0 else "").ljust(12) + MODEL_NAMES[model].rjust(4)
                lines.append(
                    label.ljust(20)
                    + "".join(
                        f"{_fmt(results.cell(question, model, 'nav', metric, d)):>{width}}"
                        for d in directions
                    )
                )
        lines.append("-" * len(head))
    return "\n".join(lines)


def format_results(results: Results) -> str:
    protocol = results.config.protocol
    text = {"annotation-split": table1, "lopo": fig6, "transfer": table3}[protocol](results)
    return text + f"\n\n{len(results.runs)} trainings in {results.seconds:.1f} s."


def _number(value: float) -> float | None:
    return None if math.isnan(value) else value  # JSON has no NaN


def as_json(results: Results) -> dict:
    """Every number, with the protocol, seeds, feature encoding and the dataset's manifest hash."""
    c = results.config
    sets = {
        s: {
            "groups": list(FEATURE_SETS[s]),
            "occupancy": (
                results.occupancy.as_dict()
                if results.occupancy and "occupancy" in FEATURE_SETS[s]
                else None
            ),
        }
        for s in c.feature_sets
    }
    cells = []
    for d in results.splits:
        for q in c.questions or _questions(results):
            for m in c.models:
                for s in c.feature_sets:
                    if not results.has(m, s):
                        continue
                    for metric in ("f1", "accuracy", "mae", "binary_f1", "binary_accuracy"):
                        cell = results.cell(q, m, s, metric, d)
                        cells.append(
                            {
                                "direction": d or None,
                                "question": q,
                                "model": m,
                                "feature_set": s,
                                "metric": metric,
                                "mean": _number(cell.mean),
                                "error": _number(cell.error),
                                "error_kind": cell.spread,
                                "n": len(cell.values),
                                "values": cell.values,
                            }
                        )
    return {
        "format": "sean-together-evaluation",
        "format_version": "1",
        "protocol": c.protocol,
        "dataset": results.dataset,
        "seeds": list(range(c.seeds)),
        "split_seed": c.split_seed,
        "group_by": c.group_by,
        "models": list(c.models),
        "hyperparameters": {m: h.as_dict() for m, h in c.hyperparameters.items() if m in c.models},
        "feature_sets": sets,
        "field_of_view": (
            {"fov_deg": 120, "rear_fov_deg": 120, "max_people": 5}
            if c.protocol == "transfer"
            else None
        ),
        "masked_values": "0 after standardisation (neural) or as they are (forest), with each "
        "group's validity mask as 0/1 columns; absent people are not GNN nodes",
        "averaging": "F1 macro over the classes present in the test truth or predictions",
        "aggregation": {
            "annotation-split": "mean and std over seeds",
            "lopo": "mean and standard error over folds (a fold: mean over seeds)",
            "transfer": "mean and std over test participants",
        }[c.protocol],
        "notes": results.notes,
        "seconds": results.seconds,
        "splits": results.splits,
        "cells": cells,
        "runs": [
            {
                "direction": r.direction or None,
                "split": r.split,
                "question": r.question,
                "model": r.model,
                "feature_set": r.feature_set,
                "seed": r.seed,
                "test_samples": r.test_samples,
                "seconds": round(r.seconds, 3),
                "training": r.training,
                "scores": r.scores,
            }
            for r in results.runs
        ],
    }
