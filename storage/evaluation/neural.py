"""The paper's three neural models (Appendix, "Model Architecture and Hyperparameters"), in torch.

* **MLP**: each step encoded by a linear layer of 256 units; the 40 encodings concatenated; dense
  layers of 512, 256 and 64 units with Leaky ReLU; a linear layer to the 5 logits.
* **Transformer**: BatchNorm over the input features, a dense layer of 256 units per step,
  sinusoidal positional encoding, 2 encoder layers (4 heads, feed-forward 512, ReLU), the 40
  outputs concatenated, then the MLP's head.
* **GNN**: a fully connected, bidirectional graph per step over the participant and the
  pedestrians around the robot; node features their pose relative to the robot, edge features
  the Euclidean distance between the two nodes, global features everything else in the feature
  set. Each of the three is encoded per step by a feed-forward network of 64 units; two
  message-passing layers (Battaglia et al. 2018) whose edge and node updates are feed-forward
  networks with one ReLU hidden layer of 64 units; the final node representations concatenated
  with the global encoding, per step, then over the steps, and the MLP's head.

Training: cross-entropy, AdamW (weight decay 0.01), minibatches, early stopping on the validation
loss (the weights of the best epoch are kept). Inputs are standardised with the training split's
statistics; a masked value is 0 after that, with its mask as a 0/1 column beside it. Everything is
seeded and training runs on one CPU thread by default (faster on a shared machine, and the sums
come out the same), so a seed gives the same model on the same machine.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from protocol.study import RATING_MIN, RATINGS

CLASSES = len(RATINGS)  # one logit per rating, lowest first
HEAD = (512, 256, 64)


@dataclass(frozen=True)
class Hyper:
    learning_rate: float
    batch_size: int
    dropout: float
    max_epochs: int = 100
    patience: int = 10  # epochs without a better validation loss before stopping

    def as_dict(self) -> dict:
        return asdict(self)


# Table A2: the best learning rate, batch size and dropout found by the paper's grid search.
# "annotation-split" is its Table 1 ("Annotation Samples"), "lopo" its Fig. 6 ("Leave-One-Out").
# The paper gives none for its Table 3 (a random forest only): the transfer protocol uses lopo's.
PAPER_HYPERPARAMETERS: dict[str, dict[str, Hyper]] = {
    "annotation-split": {
        "mlp": Hyper(0.003, 256, 0.1),
        "gnn": Hyper(0.003, 512, 0.0),
        "transformer": Hyper(0.003, 512, 0.0),
    },
    "lopo": {
        "mlp": Hyper(0.001, 512, 0.1),
        "gnn": Hyper(0.001, 512, 0.5),
        "transformer": Hyper(0.0003, 512, 0.0),
    },
}
PAPER_HYPERPARAMETERS["transfer"] = PAPER_HYPERPARAMETERS["lopo"]


def _torch():
    try:
        import torch
    except ImportError as exc:  # pragma: no cover - depends on the environment
        from storage.evaluation.features import EvaluationError

        raise EvaluationError(
            "the neural models need torch: pip install 'sean-together[baseline]'"
        ) from exc
    return torch


def build_model(
    name: str,
    *,
    steps: int,
    step_dim: int,
    global_dim: int = 0,
    nodes: int = 0,
    dropout: float = 0.0,
):
    torch = _torch()
    nn = torch.nn

    def head(inputs: int) -> nn.Module:
        layers, width = [], inputs
        for units in HEAD:
            layers += [nn.Linear(width, units), nn.LeakyReLU(), nn.Dropout(dropout)]
            width = units
        return nn.Sequential(*layers, nn.Linear(width, CLASSES))

    class MLP(nn.Module):
        def __init__(self):
            super().__init__()
            self.encode = nn.Linear(step_dim, 256)
            self.drop = nn.Dropout(dropout)
            self.head = head(steps * 256)

        def forward(self, x, nodes=None, node_mask=None):
            return self.head(self.drop(self.encode(x).flatten(1)))

    class Transformer(nn.Module):
        def __init__(self, d_model: int = 256):
            super().__init__()
            self.norm = nn.BatchNorm1d(step_dim)
            self.encode = nn.Linear(step_dim, d_model)
            position = torch.arange(steps, dtype=torch.float32)[:, None]
            rate = torch.exp(
                torch.arange(0, d_model, 2, dtype=torch.float32) * (-math.log(10000.0) / d_model)
            )
            pe = torch.zeros(steps, d_model)
            pe[:, 0::2] = torch.sin(position * rate)
            pe[:, 1::2] = torch.cos(position * rate)
            self.register_buffer("positions", pe[None])
            layer = nn.TransformerEncoderLayer(
                d_model, 4, 512, dropout, activation="relu", batch_first=True
            )
            self.encoder = nn.TransformerEncoder(layer, 2, enable_nested_tensor=False)
            self.head = head(steps * d_model)

        def forward(self, x, nodes=None, node_mask=None):
            x = self.norm(x.transpose(1, 2)).transpose(1, 2)  # over (batch, step) per feature
            x = self.encode(x) + self.positions
            return self.head(self.encoder(x).flatten(1))

    def ffn(inputs: int, outputs: int = 64) -> nn.Module:
        return nn.Sequential(nn.Linear(inputs, 64), nn.ReLU(), nn.Linear(64, outputs))

    class MessagePassing(nn.Module):
        """One graph-network block (Battaglia et al. 2018) on an edge list: each edge updated
        from itself and its two nodes, each node from itself and the sum of its incoming edges.

        The edge update's first layer is linear in [edge, sender, receiver]; it is computed as
        three products summed, the node terms once per node rather than once per edge: the same
        function as the concatenated form."""

        def __init__(self):
            super().__init__()
            self.edge_in = nn.Linear(64, 64)
            self.sender = nn.Linear(64, 64, bias=False)
            self.receiver = nn.Linear(64, 64, bias=False)
            self.edge_out = nn.Linear(64, 64)
            self.node = ffn(2 * 64)

        def forward(self, h, e, send, receive):
            """h (nodes, 64); e (edges, 64); send, receive (edges,) node indices."""
            hidden = torch.relu(self.edge_in(e) + self.sender(h)[send] + self.receiver(h)[receive])
            e = self.edge_out(hidden)
            incoming = torch.zeros_like(h).index_add_(0, receive, e)
            return self.node(torch.cat([h, incoming], -1)), e

    class GNN(nn.Module):
        """Per step, a fully connected bidirectional graph over the people present: absent slots
        are no nodes (their representation stays 0) and have no edges."""

        def __init__(self):
            super().__init__()
            self.node_encoder = ffn(4)  # x, y, cos, sin relative to the robot
            self.edge_encoder = ffn(1)  # the distance between the two nodes
            self.global_encoder = ffn(global_dim) if global_dim else None
            self.blocks = nn.ModuleList([MessagePassing(), MessagePassing()])
            self.drop = nn.Dropout(dropout)
            self.head = head(steps * (nodes + (1 if global_dim else 0)) * 64)

        def forward(self, x, nodes_in, node_mask):
            b, t, m = node_mask.shape
            present = node_mask.reshape(-1)
            flat = nodes_in.reshape(-1, nodes_in.shape[-1])
            ids = torch.nonzero(present).squeeze(1)
            pairs = (
                node_mask[..., :, None] & node_mask[..., None, :] & ~torch.eye(m, dtype=torch.bool)
            )
            bi, ti, i, j = torch.nonzero(pairs, as_tuple=True)  # the edge from j to i
            base = (bi * t + ti) * m
            receive, send = base + i, base + j
            h = torch.zeros(len(present), 64, dtype=x.dtype)
            h[ids] = self.node_encoder(flat[ids])
            distance = torch.linalg.vector_norm(flat[receive, :2] - flat[send, :2], dim=-1)
            e = self.edge_encoder(distance[:, None])
            keep = present[:, None].to(x.dtype)
            for block in self.blocks:
                h, e = block(h, e, send, receive)
                h = self.drop(h) * keep
            parts = [h.reshape(b, t, m * 64)]
            if self.global_encoder is not None:
                parts.append(self.global_encoder(x))
            return self.head(torch.cat(parts, -1).flatten(1))

    models = {"mlp": MLP, "transformer": Transformer, "gnn": GNN}
    if name not in models:
        raise ValueError(f"unknown neural model {name!r}")
    return models[name]()


@dataclass
class Standardiser:
    """Per column: (x - mean) / std over the valid training values; masked values become 0."""

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray, valid: np.ndarray | None) -> Standardiser:
        flat = np.nan_to_num(x.reshape(-1, x.shape[-1]).astype(np.float64))
        if valid is None:
            mean, std = flat.mean(0), flat.std(0)
        else:
            w = np.broadcast_to(valid, x.shape).reshape(-1, x.shape[-1]).astype(np.float64)
            count = np.maximum(w.sum(0), 1)
            mean = (flat * w).sum(0) / count
            std = np.sqrt((((flat - mean) ** 2) * w).sum(0) / count)
        return cls(mean.astype(np.float32), np.where(std > 1e-6, std, 1.0).astype(np.float32))

    def __call__(self, x: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
        out = (x - self.mean) / self.std
        return out if valid is None else np.where(valid, out, 0.0).astype(np.float32)


@dataclass
class TrainedNet:
    model: object
    scale: Standardiser
    node_scale: Standardiser | None
    epochs: int  # trained for
    best_epoch: int
    parameters: int


class NeuralClassifier:
    """fit(train, validation) then predict(test): 5-point ratings in, 5-point ratings out.

    `x` is (N, T, D) per-step inputs whose `valid` (N, T, D) says where a value is data; for the
    GNN also `nodes` (N, T, M, 4) and `node_mask` (N, T, M), with `x` its global features."""

    def __init__(self, name: str, hyper: Hyper, *, seed: int, threads: int | None = 1):
        self.name, self.hyper, self.seed, self.threads = name, hyper, seed, threads
        self.trained: TrainedNet | None = None

    def _tensors(self, x, valid, nodes, node_mask):
        torch = _torch()
        net = self.trained
        xs = torch.from_numpy(net.scale(x, valid))
        if self.name != "gnn":
            return xs, None, None
        ns = torch.from_numpy(net.node_scale(nodes, node_mask[..., None]))
        return xs, ns, torch.from_numpy(np.asarray(node_mask, bool))

    def fit(self, train: dict, validation: dict) -> NeuralClassifier:
        torch = _torch()
        hyper = self.hyper
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            previous_threads = torch.get_num_threads()
            torch.set_num_threads(self.threads or previous_threads)
            try:
                self._fit(torch, train, validation, hyper)
            finally:
                torch.set_num_threads(previous_threads)
        return self

    def _fit(self, torch, train, validation, hyper):
        x, valid = train["x"], train["valid"]
        scale = Standardiser.fit(x, valid)
        node_scale = None
        if self.name == "gnn":
            node_scale = Standardiser.fit(train["nodes"], train["node_mask"][..., None])
        t, d = x.shape[1], x.shape[2]
        model = build_model(
            self.name,
            steps=t,
            step_dim=d,
            global_dim=d,
            nodes=train["nodes"].shape[2] if self.name == "gnn" else 0,
            dropout=hyper.dropout,
        )
        parameters = sum(p.numel() for p in model.parameters())
        self.trained = TrainedNet(model, scale, node_scale, 0, 0, parameters)
        tx, tn, tm = self._tensors(x, valid, train.get("nodes"), train.get("node_mask"))
        ty = torch.from_numpy(np.asarray(train["y"], np.int64) - RATING_MIN)
        vx, vn, vm = self._tensors(
            validation["x"],
            validation["valid"],
            validation.get("nodes"),
            validation.get("node_mask"),
        )
        vy = torch.from_numpy(np.asarray(validation["y"], np.int64) - RATING_MIN)
        optimiser = torch.optim.AdamW(model.parameters(), lr=hyper.learning_rate, weight_decay=0.01)
        loss_fn = torch.nn.CrossEntropyLoss()
        generator = torch.Generator().manual_seed(self.seed)
        best, best_state, best_epoch, epoch = math.inf, None, 0, 0
        n = len(ty)
        for epoch in range(1, hyper.max_epochs + 1):
            model.train()
            order = torch.randperm(n, generator=generator)
            for start in range(0, n, hyper.batch_size):
                rows = order[start : start + hyper.batch_size]
                if len(rows) < 2 and self.name == "transformer":
                    continue  # BatchNorm needs more than one value per feature
                optimiser.zero_grad()
                logits = model(
                    tx[rows], None if tn is None else tn[rows], None if tm is None else tm[rows]
                )
                loss_fn(logits, ty[rows]).backward()
                optimiser.step()
            loss = self._loss(model, loss_fn, vx, vn, vm, vy) if len(vy) else -epoch
            if loss < best - 1e-6:
                best, best_epoch = loss, epoch
                best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
            elif epoch - best_epoch >= hyper.patience:
                break
        model.load_state_dict(best_state)
        self.trained = TrainedNet(model.eval(), scale, node_scale, epoch, best_epoch, parameters)

    @staticmethod
    def _loss(model, loss_fn, vx, vn, vm, vy) -> float:
        torch = _torch()
        model.eval()
        with torch.inference_mode():
            logits = model(vx, vn, vm)
            return float(loss_fn(logits, vy))

    def predict(self, test: dict) -> np.ndarray:
        torch = _torch()
        if self.trained is None:
            raise RuntimeError("predict before fit")
        x, n, m = self._tensors(test["x"], test["valid"], test.get("nodes"), test.get("node_mask"))
        model = self.trained.model.eval()
        with torch.inference_mode():
            logits = model(x, n, m)
        return logits.argmax(1).numpy().astype(np.int64) + RATING_MIN
