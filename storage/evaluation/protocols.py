"""The paper's evaluations: `run(ds, protocol=...)` trains every model on every split and returns
each score per seed and per fold (`Results`), aggregated as the paper did."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from storage.dataset import Dataset
from storage.evaluation import splits as splitting
from storage.evaluation.features import (
    FEATURE_SETS,
    EvaluationError,
    Inputs,
    OccupancyEncoding,
    build_inputs,
    choose_occupancy,
    manifest_sha256,
    resnet_occupancy,
)
from storage.evaluation.neural import PAPER_HYPERPARAMETERS, Hyper, NeuralClassifier

PROTOCOLS = ("annotation-split", "lopo", "transfer")
MODELS = ("random", "rf", "mlp", "gnn", "transformer")
NEURAL = ("mlp", "gnn", "transformer")
MODEL_NAMES = {"random": "R", "rf": "RF", "mlp": "MLP", "gnn": "GNN", "transformer": "T"}
METRICS = ("f1", "accuracy", "mae", "binary_f1", "binary_accuracy")
# The paper: Table 1 all three feature sets; Fig. 6 Nav.+Facial; Table 3 Nav. (no faces outside VR)
DEFAULT_FEATURE_SETS = {
    "annotation-split": ["facial", "nav", "nav+facial"],
    "lopo": ["nav+facial"],
    "transfer": ["nav"],
}
DEFAULT_SEEDS = {"annotation-split": 10, "lopo": 1, "transfer": 1}
FOREST_TREES = 100


@dataclass
class Config:
    protocol: str = "annotation-split"
    models: tuple[str, ...] = MODELS
    feature_sets: list[str] | None = None
    questions: list[str] | None = None
    seeds: int | None = None
    split_seed: int = 0
    group_by: str = "participant"
    mode: str | None = None  # vr, real or all; None: the paper's (VR for Table 1 and Fig. 6)
    resnet_weights: Path | None = None
    pooled_occupancy: bool = False
    hyperparameters: dict[str, Hyper] | None = None  # default: Table A2 for the protocol
    threads: int | None = None

    def resolved(self) -> Config:
        if self.protocol not in PROTOCOLS:
            raise EvaluationError(
                f"unknown protocol {self.protocol!r}; choose from {', '.join(PROTOCOLS)}"
            )
        unknown = [m for m in self.models if m not in MODELS]
        if unknown or not self.models:
            raise EvaluationError(
                f"unknown model(s) {', '.join(unknown) or '(none)'}; choose "
                f"from {', '.join(MODELS)}"
            )
        sets = self.feature_sets or DEFAULT_FEATURE_SETS[self.protocol]
        bad = [s for s in sets if s not in FEATURE_SETS]
        if bad:
            raise EvaluationError(
                f"unknown feature set(s) {', '.join(bad)}; choose from {', '.join(FEATURE_SETS)}"
            )
        if self.protocol == "transfer" and sets != ["nav"]:
            raise EvaluationError(
                "the transfer protocol uses the Nav. features only (the "
                "paper's real-world data has no faces)"
            )
        seeds = DEFAULT_SEEDS[self.protocol] if self.seeds is None else self.seeds
        if isinstance(seeds, bool) or not isinstance(seeds, int) or not 1 <= seeds <= 1000:
            raise EvaluationError("seeds must be an integer from 1 to 1000")
        if self.mode not in (None, "vr", "real", "all"):
            raise EvaluationError(f"mode must be vr, real or all, not {self.mode!r}")
        if self.protocol == "transfer" and self.mode not in (None, "all"):
            raise EvaluationError("the transfer protocol uses both modes (VR and real)")
        hyper = dict(PAPER_HYPERPARAMETERS[self.protocol])
        hyper.update(self.hyperparameters or {})
        return Config(
            self.protocol,
            tuple(dict.fromkeys(self.models)),
            list(sets),
            self.questions,
            seeds,
            self.split_seed,
            self.group_by,
            self.mode,
            self.resnet_weights,
            self.pooled_occupancy,
            hyper,
            self.threads,
        )


@dataclass
class Run:
    """One model trained once: a seed on a split, for a question and a feature set."""

    direction: str  # "" except in the transfer protocol
    split: str
    question: str
    model: str
    feature_set: str
    seed: int
    scores: dict[str, float]
    test_samples: int
    seconds: float
    training: dict = field(default_factory=dict)


@dataclass
class Cell:
    """A table cell: the values it aggregates and how (std over seeds, SE over folds)."""

    values: list[float]
    spread: str  # "std" or "se"

    @property
    def mean(self) -> float:
        return float(np.mean(self.values)) if self.values else math.nan

    @property
    def error(self) -> float:
        """NaN for fewer than two values: one seed or one fold has no spread to show."""
        n = len(self.values)
        if n < 2:
            return math.nan
        if self.spread == "se":
            return float(np.std(self.values, ddof=1) / math.sqrt(n))
        return float(np.std(self.values))


@dataclass
class Results:
    config: Config
    dataset: dict  # path, manifest hash, samples, participants
    occupancy: OccupancyEncoding | None
    runs: list[Run]
    splits: dict[str, list[dict]]
    notes: list[str]
    seconds: float = 0.0

    @property
    def directions(self) -> list[str]:
        return list(dict.fromkeys(r.direction for r in self.runs)) or [""]

    def has(self, model: str, feature_set: str) -> bool:
        return any(r.model == model and r.feature_set == feature_set for r in self.runs)

    def cell(
        self, question: str, model: str, feature_set: str, metric: str, direction: str = ""
    ) -> Cell:
        """Table 1: the mean and std over seeds of the one test set's score. Fig. 6 and Table 3:
        the score per fold (the mean over seeds when there are several), then the mean and the
        SE (Fig. 6) or the std (Table 3, whose cells are mean +- std) over folds."""
        runs = [
            r
            for r in self.runs
            if (r.question, r.model, r.feature_set, r.direction)
            == (question, model, feature_set, direction)
            and not math.isnan(r.scores[metric])
        ]
        if self.config.protocol == "annotation-split":
            return Cell([r.scores[metric] for r in runs], "std")
        per_fold: dict[str, list[float]] = {}
        for r in runs:
            per_fold.setdefault(r.split, []).append(r.scores[metric])
        values = [float(np.mean(v)) for v in per_fold.values()]
        return Cell(values, "se" if self.config.protocol == "lopo" else "std")


def _scores(
    y_true: np.ndarray, y_pred: np.ndarray, low_true: np.ndarray, low_rules: list[set[int]]
) -> dict[str, float]:
    from sklearn.metrics import accuracy_score, f1_score

    low_pred = np.array([p in r for p, r in zip(y_pred.tolist(), low_rules)])
    return {
        "f1": float(f1_score(y_true, y_pred, average="macro", zero_division=0)),
        "accuracy": float(accuracy_score(y_true, y_pred)),
        "mae": float(np.mean(np.abs(y_true - y_pred))),
        "binary_f1": float(f1_score(low_true, low_pred, average="macro", zero_division=0)),
        "binary_accuracy": float(accuracy_score(low_true, low_pred)),
    }


def _low_rules(ds: Dataset, question: str) -> list[set[int]]:
    """Per sample, the ratings that are 'low' for this question in the study of its session."""
    by_session: dict[str, set[int]] = {}
    for study in ds.manifest["studies"]:
        rule = next(
            (set(q["low_ratings"]) for q in study["questions"] if q["id"] == question), set()
        )
        for session in study["sessions"]:
            by_session[session] = rule
    return [by_session.get(str(s), set()) for s in np.asarray(ds.meta["session_id"]).tolist()]


def fit_predict(
    model: str, inputs: Inputs, split: splitting.Split, y: np.ndarray, seed: int, config: Config
) -> tuple[np.ndarray, dict]:
    """Train `model` on the split's training (and, for early stopping, validation) samples with
    this seed; its 5-point predictions for the test samples, and what training did. `config`
    must be resolved (its hyperparameters filled in)."""
    if model == "random":  # a draw from the training labels, so from their distribution
        rng = np.random.default_rng([seed, 7])
        return rng.choice(y[split.train], size=len(split.test), replace=True), {}
    if model == "rf":
        from sklearn.ensemble import RandomForestClassifier

        forest = RandomForestClassifier(
            n_estimators=FOREST_TREES, min_samples_split=2, random_state=seed, n_jobs=config.threads
        )
        forest.fit(inputs.flat(split.train), y[split.train])
        return forest.predict(inputs.flat(split.test)).astype(np.int64), {}
    net = NeuralClassifier(
        model, config.hyperparameters[model], seed=seed, threads=config.threads or 1
    )
    train = inputs.neural(split.train, model) | {"y": y[split.train]}
    validation = inputs.neural(split.validation, model) | {"y": y[split.validation]}
    net.fit(train, validation)
    trained = net.trained
    return net.predict(inputs.neural(split.test, model)), {
        "epochs": trained.epochs,
        "best_epoch": trained.best_epoch,
        "parameters": trained.parameters,
    }


def run(ds: Dataset, config: Config | None = None, *, progress=None) -> Results:
    """Every model of `config` on the protocol's splits, for every question and feature set."""
    try:
        import sklearn  # noqa: F401
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise EvaluationError(
            "the evaluation needs scikit-learn: pip install 'sean-together[baseline]'"
        ) from exc
    started = time.monotonic()
    config = (config or Config()).resolved()
    questions = config.questions or ds.question_ids
    bad = [q for q in questions if q not in ds.question_ids]
    if bad:
        raise EvaluationError(
            f"unknown question(s) {', '.join(bad)}; the dataset has {', '.join(ds.question_ids)}"
        )
    groups, note = splitting.participant_groups(ds, config.group_by)
    notes = [note] if note else []
    modes = set(np.asarray(ds.meta["mode"]).astype(str)[splitting.labelled(ds)].tolist())
    mode = config.mode
    if mode is None:  # the paper's Table 1 and Fig. 6 are on its VR data
        mode = "vr" if config.protocol != "transfer" and "vr" in modes else "all"
        if mode == "vr" and modes - {"vr"}:
            notes.append(
                "VR samples only, as the paper's Table 1 and Fig. 6 (--mode all pools "
                "the real-world ones in)"
            )
    rows = splitting.labelled(ds, mode)
    if config.protocol == "annotation-split":
        split = splitting.annotation_split(ds, groups, rows=rows, split_seed=config.split_seed)
        plan = {"": [split]}
        if split.info["participants_without_test_samples"]:
            notes.append(
                f"{len(split.info['participants_without_test_samples'])} participants "
                f"lack a before or an after sample and have no test sample"
            )
    elif config.protocol == "lopo":
        plan = {"": splitting.lopo_splits(ds, groups, rows=rows, split_seed=config.split_seed)}
    else:
        plan = splitting.transfer_splits(ds, groups, split_seed=config.split_seed)
        notes.append(
            "pedestrians restricted to the robot's 120° front and back fields of view "
            "and the 5 nearest in them, for VR and real-world samples alike"
        )
        exported = ds.manifest.get("options") or {}
        if exported.get("fov_deg") is not None and exported["fov_deg"] < 120:
            notes.append(f"the export already kept only a {exported['fov_deg']}° field of view")

    needs_occupancy = any("occupancy" in FEATURE_SETS[s] for s in config.feature_sets)
    occupancy, values = None, None
    if needs_occupancy:
        occupancy, weights = choose_occupancy(
            ds, config.resnet_weights, pooled=config.pooled_occupancy
        )
        if weights is not None:
            values = resnet_occupancy(ds, weights)
    inputs = {
        s: build_inputs(
            ds,
            s,
            occupancy=occupancy,
            occupancy_values=values,
            field_of_view=config.protocol == "transfer",
        )
        for s in config.feature_sets
    }

    jobs = [
        (d, sp, q, m, s, seed)
        for d, sps in plan.items()
        for sp in sps
        for q in questions
        for s in config.feature_sets
        for m in config.models
        if not (m == "gnn" and "spatial" not in FEATURE_SETS[s])
        for seed in range(config.seeds)
    ]
    y_by_q = {q: np.asarray(ds.ratings(q)).astype(np.int64) for q in questions}
    low_by_q = {q: np.asarray(ds.low(q)) == 1 for q in questions}
    rules_by_q = {q: _low_rules(ds, q) for q in questions}
    runs = []
    for done, (direction, split, question, model, feature_set, seed) in enumerate(jobs, 1):
        if progress:
            progress(
                done,
                len(jobs),
                f"{direction} {split.name} {question} {model} {feature_set} seed {seed}".strip(),
            )
        t0 = time.monotonic()
        y = y_by_q[question]
        y_pred, training = fit_predict(model, inputs[feature_set], split, y, seed, config)
        test = split.test
        scores = _scores(
            y[test], y_pred, low_by_q[question][test], [rules_by_q[question][i] for i in test]
        )
        runs.append(
            Run(
                direction,
                split.name,
                question,
                model,
                feature_set,
                seed,
                scores,
                len(test),
                time.monotonic() - t0,
                training,
            )
        )
    participants = sorted(set(groups[rows].tolist()))
    dataset = {
        "path": str(ds.path),
        "manifest_sha256": manifest_sha256(ds),
        "samples": len(ds),
        "labelled_samples": len(rows),
        "mode": mode,
        "participants": participants,
        "modes": sorted(set(np.asarray(ds.meta["mode"]).astype(str).tolist())),
    }
    split_info = {d: [sp.as_dict(ds) for sp in sps] for d, sps in plan.items()}
    return Results(config, dataset, occupancy, runs, split_info, notes, time.monotonic() - started)
