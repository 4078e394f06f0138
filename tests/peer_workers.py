"""Functions that run in the worker processes of tests/test_peers.py (``spawn`` imports
them by module name, so they live outside the test module)."""

import torch
from teamdfa.extract.peers import Peers


def layer_of(rank: int) -> torch.nn.Linear:
    layer = torch.nn.Linear(3, 2)
    with torch.no_grad():
        for p in layer.parameters():
            p.fill_(float(rank + 1))
            p.grad = torch.full_like(p, 10.0 * (rank + 1))
    return layer


def group_ops(peers: Peers) -> dict:
    layer = layer_of(peers.rank)
    layer.bias.grad = None if peers.rank == 1 else layer.bias.grad  # a missing gradient
    peers.average_gradients(layer.parameters())
    peers.broadcast(layer.parameters())
    return {
        "weight_grad": layer.weight.grad.unique().tolist(),
        "bias_grad": layer.bias.grad.unique().tolist(),
        "weight": layer.weight.unique().tolist(),
        "total": peers.total(peers.rank, 1.5),
        "any": [peers.any(peers.rank == 1), peers.any(False)],
    }


def worker_checks(peers: Peers) -> None:
    seen = group_ops(peers)
    expected = {
        "weight_grad": [15.0], "bias_grad": [5.0], "weight": [1.0],
        "total": [1.0, 3.0], "any": [True, False],
    }  # fmt: skip
    if seen != expected:
        raise AssertionError(f"worker saw {seen}")


def failing_worker(peers: Peers) -> None:
    raise ValueError("boom")


def waiting_worker(peers: Peers) -> None:
    peers.total(1.0)  # blocks until the leader joins the collective (or leaves)


def _refuse_to_load():
    raise ValueError("this argument does not load in a worker")


class LoadsOnlyInTheLeader:
    """Pickles in the leader; unpickling it (in a worker) raises."""

    def __reduce__(self):
        return (_refuse_to_load, ())
