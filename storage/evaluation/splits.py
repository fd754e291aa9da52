"""Who is trained, validated and tested on: the paper's three evaluation protocols as index sets.

All splits are over samples that have every question answered (a rating of 1-5 for each), so the
same split serves every question. Randomness comes from one `split_seed`, independent of the
model seeds: the paper trained its 10 seeds on one fixed split (Table 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from storage.dataset import Dataset
from storage.evaluation.features import EvaluationError

GROUPINGS = {"code": "participant_code", "participant": "participant_id", "session": "session_id"}
VALIDATION_FRACTION = 0.2  # the paper's 80/20 train/validation split


@dataclass
class Split:
    """One train / validation / test partition (indices into the dataset); `name` is the held-out
    participant for a fold, or "annotation" / a transfer direction."""

    name: str
    train: np.ndarray
    validation: np.ndarray
    test: np.ndarray
    info: dict = field(default_factory=dict)

    def as_dict(self, ds: Dataset) -> dict:
        ids = ds.meta["sample_id"]
        return {
            "name": self.name,
            "train": len(self.train),
            "validation": len(self.validation),
            "test_samples": [str(ids[i]) for i in self.test],
            **self.info,
        }


def participant_groups(ds: Dataset, group_by: str = "participant") -> tuple[np.ndarray, str]:
    """Who is one participant. By default the participant id (`meta/participant_id`): the server's
    participant row, which a second session of the same person shares, so one person's sessions
    are one group and two people typed with the same code are two. `code` groups by the free-text
    code instead; when every sample has the same code there is no one to tell apart, so each
    participant id counts as one. `session` makes each session a group."""
    if group_by not in GROUPINGS:
        raise EvaluationError(f"group_by must be one of {', '.join(GROUPINGS)}")
    groups = np.asarray(ds.meta[GROUPINGS[group_by]]).astype(str)
    if group_by == "code":
        ids = np.asarray(ds.meta["participant_id"]).astype(str)
        groups = np.where(groups != "", groups, ids)
        if len(set(groups.tolist())) < 2 <= len(set(ids.tolist())):
            return ids, (
                f"every sample has participant code {groups[0]!r}: participants are "
                f"told apart by participant id instead (one per session)"
            )
    return groups, ""


def labelled(ds: Dataset, mode: str = "all") -> np.ndarray:
    """Samples with a 1-5 rating for every question (and of this `meta/mode`, unless "all")."""
    ok = (np.asarray(ds.labels["ratings"]) > 0).all(axis=1)
    if mode != "all":
        ok &= np.asarray(ds.meta["mode"]).astype(str) == mode
    return np.flatnonzero(ok)


def train_validation(
    rows: np.ndarray, rng: np.random.Generator, fraction: float = VALIDATION_FRACTION
) -> tuple[np.ndarray, np.ndarray]:
    """A random 80/20 split of `rows` (by sample, as the paper did)."""
    rows = rng.permutation(np.asarray(rows))
    n_val = round(len(rows) * fraction) if len(rows) > 1 else 0
    return np.sort(rows[n_val:]), np.sort(rows[:n_val])


def annotation_split(
    ds: Dataset, groups: np.ndarray, *, rows: np.ndarray | None = None, split_seed: int = 0
) -> Split:
    """The paper's Table 1: the test set is two random samples per participant, one taken before
    and one after a behaviour change (the 120 samples its human annotators saw); the rest is
    split 80/20 into training and validation. A participant without both a before and an after
    sample has no test sample (their samples are all training data), and the split says so."""
    rng = np.random.default_rng([split_seed, 1])
    rows = labelled(ds) if rows is None else rows
    phase = np.asarray(ds.meta["phase"]).astype(str)
    test, without = [], []
    for person in sorted(set(groups[rows].tolist())):
        mine = rows[groups[rows] == person]
        before, after = mine[phase[mine] == "before"], mine[phase[mine] == "after"]
        if len(before) and len(after):
            test += [int(rng.choice(before)), int(rng.choice(after))]
        else:
            without.append(person)
    if not test:
        raise EvaluationError(
            "no participant has both a before and an after sample: the "
            "annotation split has no test set"
        )
    test = np.array(sorted(test))
    train, validation = train_validation(np.setdiff1d(rows, test), rng)
    return Split(
        "annotation", train, validation, test, {"participants_without_test_samples": without}
    )


def lopo_splits(
    ds: Dataset, groups: np.ndarray, *, rows: np.ndarray | None = None, split_seed: int = 0
) -> list[Split]:
    """The paper's Fig. 6: one fold per participant, whose samples are the test set; the other
    participants' samples split 80/20 into training and validation."""
    rows = labelled(ds) if rows is None else rows
    people = sorted(set(groups[rows].tolist()))
    if len(people) < 2:
        raise EvaluationError(
            f"leave-one-participant-out needs at least 2 participants, this "
            f"data has {len(people)} (each `sean-together demo` run adds a "
            f"simulated participant)"
        )
    folds = []
    for k, person in enumerate(people):
        rng = np.random.default_rng([split_seed, 2, k])
        test = rows[groups[rows] == person]
        train, validation = train_validation(rows[groups[rows] != person], rng)
        folds.append(Split(person, train, validation, test))
    return folds


def transfer_splits(
    ds: Dataset, groups: np.ndarray, *, split_seed: int = 0
) -> dict[str, list[Split]]:
    """The paper's Table 3, by `meta/mode`: VR->VR and Real->Real leave one participant out
    within one mode; VR->Real trains on all the VR data (80/20 train/validation) and tests on
    each real-world participant's samples, the test sets of the Real->Real folds."""
    rows = labelled(ds)
    mode = np.asarray(ds.meta["mode"]).astype(str)
    vr, real = rows[mode[rows] == "vr"], rows[mode[rows] == "real"]
    missing = [name for name, r in (("vr", vr), ("real", real)) if not len(r)]
    if missing:
        raise EvaluationError(
            f"the transfer protocol needs VR and real-world samples; this "
            f"data has none with mode {' or '.join(missing)} (`sean-together "
            f"demo --mode real` simulates a real-world session)"
        )
    out = {
        "VR→VR": lopo_splits(ds, groups, rows=vr, split_seed=split_seed),
        "Real→Real": lopo_splits(ds, groups, rows=real, split_seed=split_seed),
    }
    train, validation = train_validation(vr, np.random.default_rng([split_seed, 3]))
    out["VR→Real"] = [Split(fold.name, train, validation, fold.test) for fold in out["Real→Real"]]
    return {k: out[k] for k in ("VR→VR", "VR→Real", "Real→Real")}
