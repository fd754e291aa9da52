"""`sean-together baseline`: the paper's random forest and random baseline on an export, evaluated
leave-one-participant-out, printed like the paper's Table 1 (needs the `baseline` extra)."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from storage.dataset import Dataset, load_dataset

FEATURE_SETS: dict[str, tuple[str, ...]] = {
    "facial": ("facial",),
    "nav": ("spatial", "goal", "occupancy"),
    "nav+facial": ("spatial", "goal", "occupancy", "facial"),
}
TABLE_NAMES = {"facial": "Facial", "nav": "Nav.", "nav+facial": "Nav.+Facial"}
METHODS = ("R", "RF")  # random sampling from the training labels; random forest
POOLED_CELLS = 9  # occupancy without embeddings: a 9 x 9 mean-pooled crop per step


class BaselineError(Exception):
    pass


def _flat(array: np.ndarray) -> np.ndarray:
    return np.asarray(array, dtype=np.float32).reshape(len(array), -1)


def _values(array: np.ndarray) -> np.ndarray:
    """Masked values are NaN in the export; the forest gets 0 there plus the mask as a feature."""
    return np.nan_to_num(_flat(array), nan=0.0)


def pooled_occupancy(crops: np.ndarray, cells: int | None = None) -> np.ndarray:
    """(N, T, P, P) int8 crops -> (N, T, cells*cells) mean occupancy in 0..1 (unknown 0.5).

    Raw pixels (5184 per step) are far too many columns for a forest on a few thousand samples;
    the paper used a ResNet-18 embedding instead, which the export adds when given weights."""
    cells = cells or POOLED_CELLS
    n, t, p, _ = crops.shape
    block = max(1, p // cells)
    size = block * cells if p >= cells else p
    out = np.empty((n, t, (size // block) ** 2), np.float32)
    for i in range(n):  # one sample at a time: the crops may be memory-mapped
        c = np.asarray(crops[i, :, :size, :size], dtype=np.float32)
        c = np.where(c < 0, 50.0, c) / 100.0
        c = c.reshape(t, size // block, block, size // block, block).mean(axis=(2, 4))
        out[i] = c.reshape(t, -1)
    return out


def group_matrix(ds: Dataset, group: str) -> np.ndarray:
    """The columns one feature group adds to the input of a sample (all 40 steps, flattened)."""
    f = ds.features
    if group == "facial":
        mask = f["facial_mask"]
        eye_lip = np.stack([mask[..., 0], mask[..., -1]], axis=-1)  # eye, lip validity per step
        return np.hstack([_values(f["facial"]), _flat(eye_lip)])
    if group == "spatial":
        return np.hstack([_values(f["participant_pose"]), _flat(f["participant_pose_mask"]),
                          _values(f["nearby_agents_pose"]), _flat(f["nearby_agents_mask"])])
    if group == "goal":
        return np.hstack([_values(f["goal"]), _flat(f["goal_mask"])])
    if group == "occupancy":
        if "map_resnet18" in f:
            occupancy = _values(f["map_resnet18"])
        else:
            occupancy = _flat(pooled_occupancy(f["occupancy"]))
        return np.hstack([occupancy, _flat(f["occupancy_mask"])])
    raise BaselineError(f"unknown feature group {group!r}")


def feature_matrix(ds: Dataset, feature_set: str) -> np.ndarray:
    return np.hstack([group_matrix(ds, g) for g in FEATURE_SETS[feature_set]])


@dataclass
class Score:
    values: list[float] = field(default_factory=list)  # one per fold

    @property
    def mean(self) -> float:
        return float(np.mean(self.values)) if self.values else float("nan")

    @property
    def std(self) -> float:
        return float(np.std(self.values)) if self.values else float("nan")


@dataclass
class Results:
    questions: list[str]
    feature_sets: list[str]
    folds: int
    samples: int
    participants: list[str]
    # (question, method, feature set, metric) -> per-fold scores; metrics: f1, accuracy, mae,
    # binary_f1, binary_accuracy
    scores: dict[tuple[str, str, str, str], Score]
    note: str = ""

    def get(self, question: str, method: str, feature_set: str, metric: str) -> Score:
        return self.scores[(question, method, feature_set, metric)]

    def as_dict(self) -> dict:
        return {
            "questions": self.questions, "feature_sets": self.feature_sets, "folds": self.folds,
            "samples": self.samples, "participants": self.participants, "note": self.note,
            "averaging": "macro over the classes present in the fold's truth or predictions; "
                         "mean and std over leave-one-participant-out folds",
            "scores": [{"question": q, "method": m, "feature_set": s, "metric": k,
                        "mean": v.mean, "std": v.std, "folds": v.values}
                       for (q, m, s, k), v in self.scores.items()],
        }


def _low_rules(ds: Dataset) -> dict[str, dict[str, set[int]]]:
    """session id -> question id -> the ratings that are 'low', from each session's study."""
    rules: dict[str, dict[str, set[int]]] = {}
    for study in ds.manifest["studies"]:
        per_question = {q["id"]: set(q["low_ratings"]) for q in study["questions"]}
        for session in study["sessions"]:
            rules[session] = per_question
    return rules


GROUPINGS = {"code": "participant_code", "participant": "participant_id",
             "session": "session_id"}


def fold_groups(ds: Dataset, group_by: str = "participant") -> tuple[np.ndarray, str]:
    """Who is held out together. A participant id is one person: a second session of the same
    person shares it, and two people typed with the same code have two (docs/dataset.md). By
    "code", the free-text code instead; when every sample has the same code (the demo's
    "DEMO"), there is no one to leave out, so each participant id counts as one."""
    if group_by not in GROUPINGS:
        raise BaselineError(f"group_by must be one of {', '.join(GROUPINGS)}")
    groups = ds.meta[GROUPINGS[group_by]]
    if group_by == "code":
        groups = np.where(groups != "", groups, ds.meta["participant_id"])
        if len(set(groups.tolist())) < 2 <= len(set(ds.meta["participant_id"].tolist())):
            return ds.meta["participant_id"], (
                f"every sample has participant code {str(groups[0])!r}: folds are by participant "
                f"id instead (one per session)")
    return groups, ""


participant_groups = fold_groups  # the name storage.evaluation gives it


def evaluate(ds: Dataset, *, seed: int = 0, n_estimators: int = 100, n_jobs: int | None = None,
             feature_sets: list[str] | None = None, questions: list[str] | None = None,
             group_by: str = "participant", progress=None) -> Results:
    """Leave-one-participant-out: for each participant, train on everyone else, test on them."""
    try:
        from sklearn.ensemble import RandomForestClassifier
        from sklearn.metrics import accuracy_score, f1_score
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise BaselineError("the baseline needs scikit-learn: pip install "
                            "'sean-together[baseline]'") from exc

    feature_sets = feature_sets or list(FEATURE_SETS)
    questions = questions or ds.question_ids
    groups, note = fold_groups(ds, group_by)
    participants = sorted(set(groups.tolist()))
    if len(participants) < 2:
        raise BaselineError(f"leave-one-participant-out needs at least 2 participants, the "
                            f"dataset has {len(participants)} (each `make demo` run adds a "
                            f"simulated participant to data/demo)")
    rules = _low_rules(ds)
    sessions = ds.meta["session_id"]
    matrices = {s: feature_matrix(ds, s) for s in feature_sets}
    scores: dict[tuple[str, str, str, str], Score] = {}
    total = len(questions) * len(feature_sets) * len(participants)
    done = 0
    for question in questions:
        y_all = ds.ratings(question).astype(np.int64)
        low_all = ds.low(question)
        rule = np.array([sorted(rules.get(s, {}).get(question, ())) for s in sessions.tolist()],
                        dtype=object)
        for feature_set in feature_sets:
            X_all = matrices[feature_set]
            for key in METHODS:
                for metric in ("f1", "accuracy", "mae", "binary_f1", "binary_accuracy"):
                    scores[(question, key, feature_set, metric)] = Score()
            for fold, held_out in enumerate(participants):
                done += 1
                if progress:
                    progress(done, total, f"{question} {feature_set} {held_out}")
                asked = y_all > 0
                test = asked & (groups == held_out)
                train = asked & (groups != held_out)
                if not test.any() or not train.any():
                    continue
                y_train, y_test = y_all[train], y_all[test]
                forest = RandomForestClassifier(n_estimators=n_estimators, min_samples_split=2,
                                                random_state=seed, n_jobs=n_jobs)
                forest.fit(X_all[train], y_train)
                rng = np.random.default_rng([seed, fold, questions.index(question)])
                predictions = {
                    "RF": forest.predict(X_all[test]).astype(np.int64),
                    # Random: a draw from the training labels, so from their distribution.
                    "R": rng.choice(y_train, size=len(y_test), replace=True),
                }
                low_true = low_all[test] == 1
                test_rules = rule[test]
                for key, y_pred in predictions.items():
                    low_pred = np.array([p in r for p, r in zip(y_pred.tolist(), test_rules)])
                    s = scores
                    s[(question, key, feature_set, "f1")].values.append(
                        f1_score(y_test, y_pred, average="macro", zero_division=0))
                    s[(question, key, feature_set, "accuracy")].values.append(
                        accuracy_score(y_test, y_pred))
                    s[(question, key, feature_set, "mae")].values.append(
                        float(np.mean(np.abs(y_test - y_pred))))
                    s[(question, key, feature_set, "binary_f1")].values.append(
                        f1_score(low_true, low_pred, average="macro", zero_division=0))
                    s[(question, key, feature_set, "binary_accuracy")].values.append(
                        accuracy_score(low_true, low_pred))
    return Results(questions, feature_sets, len(participants), len(ds), participants, scores,
                   note)


def _cell(score: Score) -> str:
    return f"{score.mean:.2f} ± {score.std:.2f}"


def format_table(results: Results) -> str:
    """Table 1's layout: per question, rows R and RF; columns F1 | accuracy | MAE, each for the
    feature sets; then the binary (low vs medium-to-high) F1 and accuracy the same way."""
    sets = results.feature_sets
    names = [TABLE_NAMES.get(s, s) for s in sets]
    width = max(13, max(len(n) for n in names) + 2)

    def block(title: str, metrics: list[tuple[str, str]]) -> list[str]:
        lines = [title]
        head1 = " " * 15 + "".join(f"{label:^{width * len(sets) + 1}}" for label, _ in metrics)
        head2 = " " * 15 + "".join(" " + "".join(f"{n:>{width}}" for n in names)
                                   for _ in metrics)
        lines += [head1.rstrip(), head2.rstrip()]
        rule = "-" * len(head2)
        for question in results.questions:
            lines.append(rule)
            for i, method in enumerate(METHODS):
                label = (question if i == 0 else "").ljust(11) + method.rjust(3) + " "
                cells = "".join(" " + "".join(
                    f"{_cell(results.get(question, method, s, metric)):>{width}}" for s in sets)
                    for _, metric in metrics)
                lines.append(label + cells)
        lines.append(rule)
        return lines

    lines = [f"Leave-one-participant-out over {results.folds} participants, {results.samples} "
             f"samples. R: random sampling from the training labels; RF: random forest (100 "
             f"trees, grown until leaves have fewer than 2 samples). mean ± std over folds; "
             f"F1 is macro-averaged. R ignores the features, so its row is the same for each."]
    if results.note:
        lines.append(f"Note: {results.note}.")
    lines += [""] + block("5-class", [("F1-Score ↑", "f1"), ("Accuracy ↑", "accuracy"),
                                       ("Mean Absolute Error ↓", "mae")])
    lines += [""] + block("Binary (low vs medium-to-high, by the study's low_ratings)",
                          [("F1-Score ↑", "binary_f1"), ("Accuracy ↑", "binary_accuracy")])
    return "\n".join(lines)


def run(args) -> int:
    from storage.dataset import DatasetError

    try:
        ds = load_dataset(args.dataset, mmap=True)
        feature_sets = args.feature_sets.split(",") if args.feature_sets else None
        unknown = [s for s in feature_sets or [] if s not in FEATURE_SETS]
        if unknown:
            raise BaselineError(f"unknown feature set(s) {', '.join(unknown)}; choose from "
                                f"{', '.join(FEATURE_SETS)}")

        def progress(done, total, note):
            if not args.quiet:
                sys.stderr.write(f"\rbaseline: {done}/{total} folds {note[:50]:<50}")
                sys.stderr.flush()

        results = evaluate(ds, seed=args.seed, n_jobs=args.jobs, feature_sets=feature_sets,
                           group_by=args.group_by, progress=progress)
        if not args.quiet:
            sys.stderr.write("\n")
    except (BaselineError, DatasetError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(format_table(results))
    if args.json:
        Path(args.json).write_text(json.dumps(results.as_dict(), indent=2) + "\n")
    return 0
