"""The paper's evaluation (storage/evaluation) on small synthetic exports: every model learns a
planted signal and does not learn shuffled labels; the three protocols split as the paper did;
the field-of-view restriction; the occupancy encodings; the command's JSON and figure."""

from __future__ import annotations

import hashlib
import json
import re

import matplotlib  # noqa: F401 - in the test extra: a missing install must fail, not skip
import numpy as np
import pytest
import sklearn  # noqa: F401
import torch

from server.cli import main
from storage.dataset import load_dataset
from storage.evaluation import PAPER_HYPERPARAMETERS, Config, Hyper, build_inputs, run
from storage.evaluation.features import (
    RESNET_ENV,
    EvaluationError,
    choose_occupancy,
    restrict_field_of_view,
)
from storage.evaluation.protocols import fit_predict
from storage.evaluation.splits import (
    Split,
    annotation_split,
    lopo_splits,
    participant_groups,
    transfer_splits,
)
from storage.synthetic import write_synthetic_export

STEPS = 4  # the models take any number of steps; 4 instead of 40 keeps training to seconds
QUICK = {
    m: Hyper(h.learning_rate, 64, h.dropout, max_epochs=25, patience=4)
    for m, h in PAPER_HYPERPARAMETERS["annotation-split"].items()
}


@pytest.fixture(scope="module")
def signal(tmp_path_factory):
    return load_dataset(
        write_synthetic_export(
            tmp_path_factory.mktemp("signal"), steps=STEPS, participants=8, per_participant=30
        )
    )


@pytest.fixture(scope="module")
def shuffled(tmp_path_factory):
    return load_dataset(
        write_synthetic_export(
            tmp_path_factory.mktemp("shuffled"),
            steps=STEPS,
            participants=8,
            per_participant=30,
            shuffle_labels=True,
        )
    )


def _by_participant(ds) -> Split:
    """Participants 0-4 train, 5 validates, 6-7 test: unseen people, as the paper's Fig. 6."""
    person = np.array([int(c[1:]) for c in ds.meta["participant_code"]])
    return Split(
        "t", np.flatnonzero(person < 5), np.flatnonzero(person == 5), np.flatnonzero(person >= 6)
    )


def _accuracy(ds, model: str, seed: int = 0) -> float:
    inputs = build_inputs(ds, "nav")
    split = _by_participant(ds)
    y = np.asarray(ds.ratings("competence")).astype(np.int64)
    config = Config(protocol="lopo", hyperparameters=QUICK).resolved()
    predicted, _ = fit_predict(model, inputs, split, y, seed, config)
    return float(np.mean(predicted == y[split.test]))


@pytest.mark.parametrize("model", ["rf", "mlp", "gnn", "transformer"])
def test_each_model_learns_a_planted_signal_and_not_shuffled_labels(signal, shuffled, model):
    chance = _accuracy(signal, "random")
    assert chance < 0.35  # five classes, drawn from the training labels
    assert _accuracy(signal, model) > chance + 0.25, "the model missed the planted signal"
    # The same features with the ratings permuted: nothing to learn, so no better than random.
    assert _accuracy(shuffled, model) < _accuracy(shuffled, "random") + 0.15


@pytest.mark.parametrize("model", ["mlp", "gnn", "transformer"])
def test_a_seed_gives_the_same_model(signal, model):
    inputs = build_inputs(signal, "nav")
    split = _by_participant(signal)
    y = np.asarray(signal.ratings("competence")).astype(np.int64)
    few = {
        m: Hyper(h.learning_rate, h.batch_size, h.dropout, max_epochs=3, patience=3)
        for m, h in QUICK.items()
    }
    config = Config(protocol="lopo", hyperparameters=few).resolved()
    first, info = fit_predict(model, inputs, split, y, 7, config)
    again, _ = fit_predict(model, inputs, split, y, 7, config)
    assert np.array_equal(first, again) and info["epochs"] >= 1 and info["parameters"] > 0


def test_the_gnn_message_passing_is_the_graph_network_block():
    """A block on the edge list is the plain graph-network block on the dense graph: edges from
    [edge, sender, receiver], nodes from [node, sum of incoming edges], absent nodes left out."""

    from storage.evaluation.neural import build_model

    torch.manual_seed(0)
    gnn = build_model("gnn", steps=1, step_dim=6, global_dim=6, nodes=5)
    h, e_dense = torch.randn(5, 64), torch.randn(5, 5, 64)
    present = torch.tensor([True, True, False, True, True])
    adjacency = present[:, None] & present[None, :] & ~torch.eye(5, dtype=torch.bool)
    receive, send = torch.nonzero(adjacency, as_tuple=True)
    for block in gnn.blocks:
        weight = torch.cat([block.edge_in.weight, block.sender.weight, block.receiver.weight], 1)
        pairs = torch.cat(
            [e_dense, h[None, :, :].expand(5, 5, 64), h[:, None, :].expand(5, 5, 64)], -1
        )  # [i, j]: from j to i
        edges = block.edge_out(torch.relu(pairs @ weight.T + block.edge_in.bias))
        edges = edges * adjacency[..., None]
        nodes = block.node(torch.cat([h, edges.sum(1)], -1))
        fast_nodes, fast_edges = block(h, e_dense[receive, send], send, receive)
        assert torch.allclose(fast_nodes, nodes, atol=1e-5)
        assert torch.allclose(fast_edges, edges[receive, send], atol=1e-5)
    # The whole model: an absent person's pose does not matter.
    x, poses = torch.randn(2, 1, 6), torch.randn(2, 1, 5, 4)
    mask = torch.tensor([[[True, True, False, True, False]]] * 2)
    moved = poses.clone()
    moved[:, :, 2] += 10
    gnn.eval()
    assert torch.allclose(gnn(x, poses, mask), gnn(x, moved, mask))


def test_the_annotation_split_is_one_before_and_one_after_sample_per_participant(tmp_path):
    ds = load_dataset(
        write_synthetic_export(tmp_path / "ds", steps=2, participants=6, per_participant=10)
    )
    groups, _ = participant_groups(ds)
    phase = np.asarray(ds.meta["phase"])
    split = annotation_split(ds, groups, split_seed=3)
    people = sorted(set(groups.tolist()))
    assert len(split.test) == 2 * len(people)
    for person in people:
        mine = split.test[groups[split.test] == person]
        assert sorted(phase[mine].tolist()) == ["after", "before"], person
    used = np.concatenate([split.train, split.validation])
    assert not set(split.test.tolist()) & set(used.tolist())  # no test sample is trained on
    assert sorted(np.concatenate([used, split.test]).tolist()) == list(range(len(ds)))
    assert abs(len(split.validation) / len(used) - 0.2) < 0.02  # 80/20
    again = annotation_split(ds, groups, split_seed=3)
    assert np.array_equal(again.test, split.test)  # the split seed fixes it
    assert not np.array_equal(annotation_split(ds, groups, split_seed=4).test, split.test)


def test_a_participant_without_an_after_sample_has_no_test_sample(tmp_path):
    path = write_synthetic_export(tmp_path / "ds", steps=2, participants=3, per_participant=6)
    phase = np.load(path / "meta" / "phase.npy")
    phase[:6] = "before"  # P00 answered only before behaviour changes
    np.save(path / "meta" / "phase.npy", phase)
    ds = load_dataset(path)
    groups, _ = participant_groups(ds)
    split = annotation_split(ds, groups)
    assert split.info["participants_without_test_samples"] == ["pa_0000"]  # P00's id
    assert len(split.test) == 4 and "pa_0000" not in set(groups[split.test].tolist())


def test_leave_one_participant_out_never_trains_on_the_held_out_participant(tmp_path):
    ds = load_dataset(
        write_synthetic_export(tmp_path / "ds", steps=2, participants=5, per_participant=10)
    )
    groups, _ = participant_groups(ds)
    folds = lopo_splits(ds, groups)
    assert [f.name for f in folds] == [f"pa_000{i}" for i in range(5)]  # participant ids
    for fold in folds:
        assert set(groups[fold.test].tolist()) == {fold.name}
        assert fold.name not in set(groups[fold.train].tolist())
        assert fold.name not in set(groups[fold.validation].tolist())
        assert len(fold.train) + len(fold.validation) + len(fold.test) == len(ds)
        assert len(fold.validation) == 8  # 20% of the other 40
    with pytest.raises(EvaluationError, match="at least 2 participants"):
        lopo_splits(ds, groups, rows=np.flatnonzero(groups == "P00"))


def test_the_transfer_protocol_splits_by_mode(tmp_path):
    ds = load_dataset(
        write_synthetic_export(
            tmp_path / "ds", steps=2, participants=4, real_participants=3, per_participant=8
        )
    )
    groups, _ = participant_groups(ds)
    mode = np.asarray(ds.meta["mode"])
    plan = transfer_splits(ds, groups)
    assert list(plan) == ["VR→VR", "VR→Real", "Real→Real"]
    for fold in plan["VR→VR"]:
        assert set(mode[np.concatenate([fold.train, fold.validation, fold.test])]) == {"vr"}
    for fold in plan["Real→Real"]:
        assert set(mode[np.concatenate([fold.train, fold.validation, fold.test])]) == {"real"}
    assert len(plan["VR→Real"]) == 3
    for fold, real in zip(plan["VR→Real"], plan["Real→Real"]):
        # trained on all the VR data, tested on the Real->Real fold's participant
        assert (
            sorted(np.concatenate([fold.train, fold.validation]).tolist())
            == np.flatnonzero(mode == "vr").tolist()
        )
        assert np.array_equal(fold.test, real.test) and set(mode[fold.test]) == {"real"}
    vr_only = load_dataset(
        write_synthetic_export(tmp_path / "vr", steps=2, participants=3, per_participant=4)
    )
    with pytest.raises(EvaluationError, match="none with mode real"):
        transfer_splits(vr_only, participant_groups(vr_only)[0])


def test_the_field_of_view_keeps_the_five_nearest_within_120_degrees_front_and_back():
    # Nearest first, as the export stores them; bearings in degrees from the robot's heading.
    bearings = [0, 90, 59, -61, 180, 121, -150, 100, 10, -20, 170]
    distance = np.arange(1, len(bearings) + 1, dtype=np.float32)
    pose = np.zeros((1, 1, 12, 4), np.float32)
    mask = np.zeros((1, 1, 12), bool)
    rad = np.radians(bearings)
    pose[0, 0, :11, 0], pose[0, 0, :11, 1] = distance * np.cos(rad), distance * np.sin(rad)
    pose[0, 0, :11, 2] = 1.0
    mask[0, 0, :11] = True
    kept_pose, kept = restrict_field_of_view(pose, mask)
    assert kept.shape == (1, 1, 5) and kept.all()
    # within +-60 degrees ahead or behind: 0, 59, 180, 121, -150, 10, -20, 170 -> nearest five
    expected = [1, 3, 5, 6, 7]
    assert np.allclose(np.hypot(kept_pose[0, 0, :, 0], kept_pose[0, 0, :, 1]), expected)
    few, few_mask = restrict_field_of_view(pose[..., :3, :], mask[..., :3])
    assert few_mask.tolist() == [[[True, True, False, False, False]]]
    assert np.isnan(few[0, 0, 2:]).all()


def test_the_nav_features_include_gaze_and_the_transfer_inputs_five_people(tmp_path):
    ds = load_dataset(
        write_synthetic_export(
            tmp_path / "ds", steps=2, participants=2, per_participant=4, people=8
        )
    )
    nav = build_inputs(ds, "nav")
    assert "gaze_direction[1]" in nav.columns and "gaze_direction_mask" in nav.columns
    assert not any(c.startswith("facial") for c in nav.columns)
    assert any(c.startswith("facial") for c in build_inputs(ds, "nav+facial").columns)
    # the participant, then the pedestrian slots anyone is ever in (the export pads to 8)
    filled = int(np.asarray(ds.features["nearby_agents_mask"]).sum(-1).max())
    assert nav.nodes.shape[2] == 1 + filled
    limited = build_inputs(ds, "nav", field_of_view=True)
    assert limited.nodes.shape[2] == 1 + 5
    assert np.isfinite(nav.flat()).all()


def test_occupancy_is_resnet18_whenever_weights_are_there(tmp_path, monkeypatch):
    from storage.occupancy import save_random_weights

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    monkeypatch.delenv(RESNET_ENV, raising=False)
    plain = load_dataset(
        write_synthetic_export(tmp_path / "plain", steps=2, participants=2, per_participant=2)
    )
    assert choose_occupancy(plain)[0].kind == "pooled-9x9"
    embedded = load_dataset(
        write_synthetic_export(
            tmp_path / "emb", steps=2, participants=2, per_participant=2, resnet=True
        )
    )
    encoding, _ = choose_occupancy(embedded)
    assert (encoding.kind, encoding.weights) == ("resnet18-export", "synthetic.pth")
    # The export's weights by content too (its manifest's options, docs/dataset.md).
    embedded.manifest["options"]["resnet_weights_sha256"] = "ab" * 32
    assert choose_occupancy(embedded)[0].weights_sha256 == "ab" * 32
    weights = save_random_weights(tmp_path / "w.pth")
    monkeypatch.setenv(RESNET_ENV, str(weights))
    encoding, found = choose_occupancy(plain)
    assert encoding.kind == "resnet18" and found == weights
    assert encoding.weights_sha256 == hashlib.sha256(weights.read_bytes()).hexdigest()
    assert choose_occupancy(plain, pooled=True)[0].kind == "pooled-9x9"
    with pytest.raises(EvaluationError, match="no such"):
        choose_occupancy(plain, tmp_path / "missing.pth")
    results = run(plain, Config(protocol="lopo", models=("random",), feature_sets=["nav"]))
    assert results.occupancy.kind == "resnet18"
    inputs = build_inputs(plain, "nav")  # without values: the pooled crop, 81 cells
    assert sum(c.startswith("occupancy[") for c in inputs.columns) == 81


def test_the_command_writes_every_number_as_json_and_draws_fig6(tmp_path, capsys):
    path = write_synthetic_export(tmp_path / "ds", steps=STEPS, participants=4, per_participant=10)
    out, png = tmp_path / "scores.json", tmp_path / "fig6.png"
    code = main(
        [
            "baseline",
            str(path),
            "--protocol",
            "lopo",
            "--models",
            "random,rf,mlp",
            "--seeds",
            "2",
            "--questions",
            "competence",
            "--max-epochs",
            "20",
            "--quiet",
            "--json",
            str(out),
            "--plot",
            str(png),
        ]
    )
    printed = capsys.readouterr()
    assert code == 0, printed.err
    assert "Fig. 6 protocol" in printed.out and "Nav.+Facial" in printed.out
    assert "standard error" in printed.out and "Occupancy" in printed.out
    report = json.loads(out.read_text())
    assert report["protocol"] == "lopo" and report["seeds"] == [0, 1]
    assert (
        report["dataset"]["manifest_sha256"]
        == hashlib.sha256((path / "manifest.json").read_bytes()).hexdigest()
    )
    assert report["feature_sets"]["nav+facial"]["occupancy"]["kind"] == "pooled-9x9"
    assert report["hyperparameters"]["mlp"]["learning_rate"] == 0.001  # Table A2, leave-one-out
    assert report["hyperparameters"]["mlp"]["batch_size"] == 512
    assert report["hyperparameters"]["mlp"]["max_epochs"] == 20  # --max-epochs
    assert len(report["runs"]) == 4 * 1 * 3 * 2  # folds x questions x models x seeds
    assert {s["name"] for s in report["splits"][""]} == {f"pa_000{i}" for i in range(4)}
    cell = next(
        c
        for c in report["cells"]
        if (c["question"], c["model"], c["metric"]) == ("competence", "rf", "binary_f1")
    )
    assert cell["error_kind"] == "se" and cell["n"] == 4
    assert cell["mean"] == pytest.approx(np.mean(cell["values"]))
    assert cell["error"] == pytest.approx(np.std(cell["values"], ddof=1) / 2)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_table1_and_table3_layouts(tmp_path, capsys):
    path = write_synthetic_export(
        tmp_path / "ds", steps=2, participants=3, real_participants=2, per_participant=8
    )
    assert main(["baseline", str(path), "--models", "random,rf", "--seeds", "2", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "Table 1 protocol" in out and "mean ± std over 2 seeds" in out
    assert re.search(r"RF\s+\d\.\d\d ± \d\.\d\d", out)
    # VR samples only, as the paper's Table 1: 3 VR participants, 2 test samples each
    assert "a test set of 6 samples" in out and "VR samples only" in out
    for name in (
        "Facial",
        "Nav.",
        "Nav.+Facial",
        "Competence",
        "Surprise",
        "Intention",
        "Mean Absolute Error",
        "Binary",
    ):
        assert name in out
    assert (
        main(
            [
                "baseline",
                str(path),
                "--protocol",
                "transfer",
                "--models",
                "rf",
                "--questions",
                "intention",
                "--quiet",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "VR→VR" in out and "VR→Real" in out and "Real→Real" in out and "120°" in out
    assert "Intention" in out and "Competence" not in out


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--models", "rf,svm"], "unknown model"),
        (["--questions", "comfort"], "unknown question"),
        (["--seeds", "0"], "from 1 to 1000"),
        (["--seeds", "true"], "not an integer"),
        (["--protocol", "transfer", "--plot", "x.png"], "transfer protocol is a table"),
        (["--protocol", "transfer", "--feature-sets", "facial"], "Nav. features only"),
    ],
)
def test_bad_options_are_refused_with_a_clear_error(tmp_path, capsys, argv, message):
    path = write_synthetic_export(tmp_path / "ds", steps=2, participants=2, per_participant=4)
    try:
        code = main(["baseline", str(path), "--quiet", *argv])
    except SystemExit as exc:  # argparse refuses bad values itself
        code = exc.code
    assert code == 2
    assert message in capsys.readouterr().err
