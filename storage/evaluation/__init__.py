"""The paper's evaluation of an export (`sean-together baseline`): its three protocols (Table 1's
annotation split, Fig. 6's leave-one-participant-out, Table 3's VR/real transfer) and its five
methods (random, random forest, MLP, GNN, Transformer). docs/dataset.md, "The evaluation".

    from storage.dataset import load_dataset
    from storage.evaluation import Config, run, format_results
    results = run(load_dataset("OUT"), Config(protocol="lopo", models=("rf", "mlp")))
    print(format_results(results))

Only numpy is needed to import this package; scikit-learn, torch and matplotlib are loaded when
used (the `baseline` extra)."""

from storage.evaluation.features import (
    FEATURE_SETS,
    EvaluationError,
    Inputs,
    OccupancyEncoding,
    build_inputs,
    restrict_field_of_view,
)
from storage.evaluation.neural import PAPER_HYPERPARAMETERS, Hyper, NeuralClassifier
from storage.evaluation.protocols import MODELS, PROTOCOLS, Config, Results, run
from storage.evaluation.report import as_json, format_results

__all__ = [
    "FEATURE_SETS",
    "MODELS",
    "PAPER_HYPERPARAMETERS",
    "PROTOCOLS",
    "Config",
    "EvaluationError",
    "Hyper",
    "Inputs",
    "NeuralClassifier",
    "OccupancyEncoding",
    "Results",
    "as_json",
    "build_inputs",
    "format_results",
    "restrict_field_of_view",
    "run",
]
