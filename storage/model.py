"""The live model: the paper's random forest per question, trained on an export, in one safe file.

A model file (`sean-together train`, docs/prediction.md) is a skops archive holding plain data
(lists, dicts, strings, numbers) and scikit-learn forests: the export options the windows were
made with, the feature set and the layout of the window arrays it reads, the questions it was
trained for (with each question's `low_ratings`), and per question one 5-class forest. Loading
never runs code from the file: skops rebuilds only the types on `TRUSTED_TYPES` and refuses a
file that names any other.

The forest's input is `storage.evaluation.features.build_inputs(...).flat()`, the evaluation's own
feature matrix: training builds it from the export's samples, prediction from a live window (the
arrays `storage.export.live.LiveBuffer.window` gives, one sample), so there is one
implementation of the model's input. P(low) is the forest's probability of the ratings the
study calls low; the binary label is whether the predicted rating is one of them (as the
evaluation scores it).
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocol.study import RATINGS
from storage.dataset import Dataset
from storage.errors import StorageError
from storage.evaluation.features import (
    FEATURE_SETS,
    EvaluationError,
    OccupancyEncoding,
    build_inputs,
)
from storage.export.features import FEATURE_GROUPS, group_layout
from storage.export.options import ExportOptions

MODEL_FORMAT = "sean-together-model/1"
FOREST_TREES = 100  # as the evaluation (storage.evaluation.protocols.FOREST_TREES)
# What a model file may contain: skops refuses to load a file naming any other type.
TRUSTED_TYPES = [
    "sklearn.ensemble._forest.RandomForestClassifier",
    "sklearn.tree._classes.DecisionTreeClassifier",
    "sklearn.tree._tree.Tree",
    "numpy.ndarray",
    "numpy.dtype",
    "numpy.int64",
    "numpy.float64",
    "builtins.tuple",
    "builtins.int",
    "builtins.float",
    "builtins.str",
    "builtins.bool",
    "builtins.list",
    "builtins.dict",
    "builtins.NoneType",
]


class ModelError(StorageError):
    """A model file that cannot be used: unreadable, unsafe, or made for other streams/study."""


@dataclass(frozen=True)
class Prediction:
    """One question's prediction from one window."""

    rating: int
    p_low: float
    low: bool
    probabilities: dict[int, float]  # rating 1..5 -> probability

    def as_dict(self) -> dict:
        return {
            "rating": self.rating,
            "p_low": self.p_low,
            "low": self.low,
            "probabilities": {str(k): v for k, v in self.probabilities.items()},
        }


def _window_arrays(feature_set: str) -> list[str]:
    """The window arrays a feature set reads (storage.evaluation.features.build_inputs)."""
    groups = FEATURE_SETS[feature_set]
    names = ["participant_pose_mask"]  # read for the GNN's nodes whatever the set
    names += ["participant_pose", "nearby_agents_pose", "nearby_agents_mask"]
    for group in groups:
        names += [n for n in FEATURE_GROUPS[group] if n != "map_resnet18"]
    return sorted(set(names))


def options_from_manifest(manifest: dict) -> ExportOptions:
    raw = dict(manifest.get("options") or {})
    fields = {f.name for f in dataclasses.fields(ExportOptions)}
    raw.pop("resnet_weights", None)  # a file name only: the live buffer gets no encoder
    kept = {k: v for k, v in raw.items() if k in fields}
    if kept.get("rear_fov_deg") is not None and kept.get("rear_fov_deg") == kept.get("fov_deg"):
        kept.pop("rear_fov_deg")  # as_dict spells "as fov_deg" out
    return ExportOptions(**kept)


class LiveModel:
    """A trained model with everything needed to check it fits a session and to use it."""

    def __init__(
        self,
        *,
        feature_set: str,
        options: ExportOptions,
        layout: dict[str, dict],
        columns: list[str],
        questions: list[dict],
        forests: dict[str, Any],
        trained_on: dict,
        sha256: str | None = None,
    ):
        self.feature_set = feature_set
        self.options = options
        self.layout = layout  # window array -> {"shape": [...], "dtype": "..."}
        self.columns = columns
        self.questions = questions  # [{"id", "text", "low_ratings"}] in the study's order
        self.forests = forests
        self.trained_on = trained_on
        self.sha256 = sha256  # of the file it was read from (None: trained, not yet read)
        self._packed: dict[str, PackedForest] | None = None  # built at the first prediction

    @property
    def question_ids(self) -> list[str]:
        return [q["id"] for q in self.questions]

    # -- inputs and predictions -------------------------------------------------------------

    def inputs(self, window: dict[str, np.ndarray]) -> np.ndarray:
        """The forest's input row of one live window: the evaluation's feature matrix of a
        one-sample dataset."""
        steps = self.options.steps
        one = Dataset(
            path=Path("."),
            manifest={"samples": 1, "time": {"steps": steps}},
            features={name: np.asarray(window[name])[None] for name in self.layout},
            labels={},
            meta={},
        )
        inputs = build_inputs(one, self.feature_set, occupancy=OccupancyEncoding("pooled-9x9"))
        if inputs.columns != self.columns:
            raise ModelError("the live window's columns differ from the model's")
        return inputs.flat()

    def predict(self, window: dict[str, np.ndarray]) -> dict[str, Prediction]:
        x = self.inputs(window)
        out = {}
        if self._packed is None:
            self._packed = {q: PackedForest(f) for q, f in self.forests.items()}
        for question in self.questions:
            forest = self.forests[question["id"]]
            proba = self._packed[question["id"]].proba(x[0])
            classes = [int(c) for c in forest.classes_]
            probabilities = {r: 0.0 for r in RATINGS}
            for c, p in zip(classes, proba.tolist()):
                probabilities[c] = round(float(p), 6)
            rating = classes[int(np.argmax(proba))]
            low = set(question["low_ratings"])
            p_low = round(sum(p for r, p in probabilities.items() if r in low), 6)
            out[question["id"]] = Prediction(rating, p_low, rating in low, probabilities)
        return out

    # -- fitting a session --------------------------------------------------------------------

    def check_fits(
        self, *, study_questions: list[dict], mode: str, live_layout: dict[str, dict] | None = None
    ) -> None:
        """Refuse (ModelError) a session this model was not made for: other questions or low
        ratings, facial features in the real world (no headset), other window arrays."""
        by_id = {q["id"]: q for q in study_questions}
        missing = [q for q in self.question_ids if q not in by_id]
        if missing:
            raise ModelError(
                f"the model predicts {', '.join(missing)}, which the session's "
                f"study does not ask (it asks {', '.join(by_id) or 'nothing'})"
            )
        for q in self.questions:
            if sorted(by_id[q["id"]]["low_ratings"]) != sorted(q["low_ratings"]):
                raise ModelError(
                    f"question {q['id']}: the model was trained with low ratings "
                    f"{sorted(q['low_ratings'])}, the study has "
                    f"{sorted(by_id[q['id']]['low_ratings'])}"
                )
        if mode == "real" and "facial" in FEATURE_SETS[self.feature_set]:
            raise ModelError(
                f"a {self.feature_set} model needs the headset's facial stream, "
                f"which a real-world session has not: train with --feature-set nav"
            )
        live = live_layout or group_layout(self.options, resnet=False)
        for name, spec in self.layout.items():
            have = live.get(name)
            if (
                have is None
                or list(have["shape"]) != list(spec["shape"])
                or have["dtype"] != spec["dtype"]
            ):
                got = "none" if have is None else f"{have['dtype']} {have['shape']}"
                raise ModelError(
                    f"window array {name}: the model needs {spec['dtype']} "
                    f"{spec['shape']}, the live session gives {got}"
                )

    # -- the file -----------------------------------------------------------------------------

    def to_state(self) -> dict:
        return {
            "format": MODEL_FORMAT,
            "feature_set": self.feature_set,
            "options": self.options.as_dict(),
            "layout": self.layout,
            "columns": self.columns,
            "questions": self.questions,
            "forests": self.forests,
            "trained_on": self.trained_on,
        }

    def save(self, path: str | Path) -> Path:
        import skops.io as sio

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        sio.dump(self.to_state(), path)
        return path

    def describe(self) -> dict:
        return {
            "feature_set": self.feature_set,
            "questions": self.question_ids,
            "options": self.options.as_dict(),
            "trained_on": self.trained_on,
        }


class PackedForest:
    """A fitted forest's trees as flat arrays, walked all at once for one row.

    `forest.predict_proba` costs a Python call (and a joblib dispatch) per tree, ~100 times what a
    tree's few comparisons cost; a live session asks for one row twice a second per question.
    This gives the same numbers (the test compares them): each tree's leaf by its own rule
    (float32 feature <= float64 threshold goes left), the leaf's class fractions normalised as
    `DecisionTreeClassifier.predict_proba` does, and their mean over the trees."""

    def __init__(self, forest):
        trees = [estimator.tree_ for estimator in forest.estimators_]
        sizes = [t.node_count for t in trees]
        offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self.roots = offsets
        self.left = np.concatenate(
            [
                np.where(t.children_left >= 0, t.children_left + o, -1)
                for t, o in zip(trees, offsets)
            ]
        )
        self.right = np.concatenate(
            [
                np.where(t.children_right >= 0, t.children_right + o, -1)
                for t, o in zip(trees, offsets)
            ]
        )
        self.feature = np.concatenate([np.maximum(t.feature, 0) for t in trees])
        self.threshold = np.concatenate([t.threshold for t in trees])
        n = forest.n_classes_
        value = np.concatenate([t.value[:, 0, :n] for t in trees]).astype(np.float64)
        total = value.sum(axis=1, keepdims=True)
        total[total == 0.0] = 1.0
        self.value = value / total
        self.leaf = self.left < 0

    def proba(self, row: np.ndarray) -> np.ndarray:
        """Class probabilities (the forest's classes_ order) of one float32 row."""
        x = np.asarray(row, dtype=np.float32).astype(np.float64)
        node = self.roots.copy()
        inner = np.flatnonzero(~self.leaf[node])
        while inner.size:
            at = node[inner]
            left = x[self.feature[at]] <= self.threshold[at]
            node[inner] = np.where(left, self.left[at], self.right[at])
            inner = inner[~self.leaf[node[inner]]]
        return self.value[node].mean(axis=0)


def load_model(path: str | Path) -> LiveModel:
    """Read a model file; ModelError (never code run) for anything but a model file of ours."""
    path = Path(path)
    try:
        data = path.read_bytes()  # read once: the hash is of the bytes the model comes from
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
        raise ModelError(f"{path}: no such model file") from None
    except OSError as exc:
        raise ModelError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    try:
        import skops.io as sio  # seconds: it imports every type it could trust
    except ImportError:  # pragma: no cover - depends on the environment
        raise ModelError("live models need skops: pip install 'sean-together[baseline]'") from None
    try:
        untrusted = set(sio.get_untrusted_types(data=data)) - set(TRUSTED_TYPES)
    except Exception as exc:  # noqa: BLE001 - not a skops archive at all
        raise ModelError(f"{path}: not a model file ({type(exc).__name__}: {exc})") from None
    if untrusted:
        raise ModelError(
            f"{path}: refused, it holds types a model file does not: {', '.join(sorted(untrusted))}"
        )
    try:
        state = sio.loads(data, trusted=TRUSTED_TYPES)
    except Exception as exc:  # noqa: BLE001 - a damaged archive
        raise ModelError(f"{path}: unreadable model file ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict) or state.get("format") != MODEL_FORMAT:
        raise ModelError(f"{path}: not a {MODEL_FORMAT} file")
    try:
        options = options_from_manifest({"options": state["options"]})
        return LiveModel(
            feature_set=state["feature_set"],
            options=options,
            layout=state["layout"],
            columns=list(state["columns"]),
            questions=list(state["questions"]),
            forests=dict(state["forests"]),
            trained_on=dict(state["trained_on"]),
            sha256=hashlib.sha256(data).hexdigest(),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelError(f"{path}: incomplete model file ({exc})") from None


def train(
    ds: Dataset,
    *,
    feature_set: str = "nav+facial",
    seed: int = 0,
    threads: int | None = None,
    trees: int = FOREST_TREES,
) -> LiveModel:
    """The paper's random forest per question on every labelled sample of the export (`trees`:
    the paper's 100; fewer only where a model's quality does not matter, in tests)."""
    from sklearn.ensemble import RandomForestClassifier

    if feature_set not in FEATURE_SETS:
        raise ModelError(
            f"unknown feature set {feature_set!r}; choose from {', '.join(FEATURE_SETS)}"
        )
    if len(ds) == 0:
        raise ModelError(f"{ds.path}: the export has no samples")
    options = options_from_manifest(ds.manifest)
    try:
        inputs = build_inputs(ds, feature_set, occupancy=OccupancyEncoding("pooled-9x9"))
    except EvaluationError as exc:
        raise ModelError(str(exc)) from None
    x = inputs.flat()
    questions = _questions(ds)
    forests = {}
    for question in questions:
        y = np.asarray(ds.ratings(question["id"]), dtype=np.int64)
        rows = y >= 1  # an unanswered question (-1) is no label
        if rows.sum() < 2:
            raise ModelError(f"question {question['id']}: fewer than two labelled samples")
        forest = RandomForestClassifier(
            n_estimators=trees, min_samples_split=2, random_state=seed, n_jobs=threads
        )
        forest.fit(x[rows], y[rows])
        forest.n_jobs = None  # one thread when predicting one row: no pool per call
        forests[question["id"]] = forest
    layout = {
        name: {"shape": list(ds.features[name].shape[1:]), "dtype": str(ds.features[name].dtype)}
        for name in _window_arrays(feature_set)
    }
    digest = hashlib.sha256((Path(ds.path) / "manifest.json").read_bytes()).hexdigest()
    return LiveModel(
        feature_set=feature_set,
        options=options,
        layout=layout,
        columns=inputs.columns,
        questions=questions,
        forests=forests,
        trained_on={
            "dataset": str(ds.path),
            "manifest_sha256": digest,
            "samples": len(ds),
            "sessions": len(set(np.asarray(ds.meta["session_id"]).tolist())),
            "occupancy": "pooled-9x9",
            "seed": seed,
        },
    )


def _questions(ds: Dataset) -> list[dict]:
    """The export's questions with their low ratings, which every study in it must agree on."""
    out = []
    for qid in ds.question_ids:
        rules, text = set(), ""
        for study in ds.manifest["studies"]:
            for q in study["questions"]:
                if q["id"] == qid:
                    rules.add(tuple(sorted(q["low_ratings"])))
                    text = q.get("text", text)
        if len(rules) != 1:
            raise ModelError(
                f"question {qid}: the export's studies disagree on its low ratings "
                f"({sorted(rules)}); export one study to train on"
            )
        out.append({"id": qid, "text": text, "low_ratings": list(next(iter(rules)))})
    return out
