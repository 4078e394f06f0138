"""Data-parallel training across the CPU cores of one machine (torch.distributed, gloo).

A distiller's minibatch is small (about a hundred walks of a 96-unit GRU), so a second
torch thread inside one process buys little: each matrix product is too small to split.
Processes that each take a share of every minibatch and average their gradients do
better. Measured on the 2-core development machine (default recipe): 85-88 ms per step
with 2 workers against 105 ms in one process with 2 threads (1.2x); per step, two
workers that each take a whole default batch (the global batch doubled) take 109 ms
against 92 ms for one process and one batch, 1.7x the walks per second. Halving the batch
does not halve a step (73% of the time): the GRU's loop over time is bound by per-step
overhead, so more workers pay off most with a larger global batch.

:func:`run_peers` starts ``world - 1`` worker processes beside the caller and connects
all of them through gloo, the CPU backend of :mod:`torch.distributed` (a rendezvous file
in a private temporary folder, then loopback TCP between the processes: nothing leaves
the machine). :class:`Peers` holds one process's side: averaging the gradients in one flat
all-reduce per step (so every process takes the same optimizer step and the models stay
identical), summing counts, agreeing on a stop, broadcasting the leader's weights.

``Peers()`` with no arguments is the single-process case: every operation is the
identity and nothing from :mod:`torch.distributed` is touched.

Examples:
    >>> import torch
    >>> solo = Peers()
    >>> solo.leader, solo.world
    (True, 1)
    >>> solo.total(2.0, 3.0)
    [2.0, 3.0]
    >>> solo.any(False)
    False
"""

from __future__ import annotations

import datetime
import multiprocessing
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterable
from typing import Any, TypeVar

import torch
import torch.distributed as dist

__all__ = ["PeerError", "Peers", "run_peers"]

T = TypeVar("T")

#: How long a collective waits for a peer (a dead peer usually fails it at once).
TIMEOUT_S = 600.0


class PeerError(RuntimeError):
    """A worker process of a data-parallel run failed (the message says which and why)."""


class Peers:
    """One process's side of a data-parallel group (rank 0 leads).

    Args:
        rank: this process's index in ``range(world)``.
        world: number of processes.
        url: the rendezvous (``file://...``) every process of the group was given.
    """

    def __init__(self, rank: int = 0, world: int = 1, url: str | None = None) -> None:
        if not 0 <= rank < world:
            raise ValueError(f"rank {rank} outside a group of {world}")
        self.rank, self.world = rank, world
        if world > 1:
            if url is None:
                raise ValueError("a group of several processes needs a rendezvous url")
            dist.init_process_group(
                "gloo",
                init_method=url,
                rank=rank,
                world_size=world,
                timeout=datetime.timedelta(seconds=TIMEOUT_S),
            )

    @property
    def leader(self) -> bool:
        return self.rank == 0

    def average_gradients(self, parameters: Iterable[torch.nn.Parameter]) -> None:
        """Replace every ``.grad`` by its mean over the group (one flat all-reduce; a
        parameter without a gradient counts as zeros and gets one)."""
        if self.world == 1:
            return
        params = [p for p in parameters if p.requires_grad]
        for p in params:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
        flat = torch.cat([p.grad.reshape(-1) for p in params])
        dist.all_reduce(flat)
        flat /= self.world
        offset = 0
        for p in params:
            p.grad.copy_(flat[offset : offset + p.numel()].view_as(p.grad))
            offset += p.numel()

    def total(self, *values: float) -> list[float]:
        """The sums of ``values`` over the group (float64)."""
        if self.world == 1:
            return [float(v) for v in values]
        buffer = torch.tensor(values, dtype=torch.float64)
        dist.all_reduce(buffer)
        return buffer.tolist()

    def any(self, flag: bool) -> bool:
        """True on every process when ``flag`` is true on any."""
        return self.total(float(bool(flag)))[0] > 0

    def broadcast(self, tensors: Iterable[torch.Tensor]) -> None:
        """Overwrite ``tensors`` in place with the leader's values."""
        if self.world == 1:
            return
        with torch.no_grad():
            for tensor in tensors:
                dist.broadcast(tensor.data, src=0)

    def close(self, *, wait: bool = True) -> None:
        """Leave the group; with ``wait``, after every other process has come to leave it
        too (an orderly end; a process that stops on an error must not wait: the others
        may be inside another collective)."""
        if self.world > 1 and dist.is_initialized():
            if wait:
                dist.barrier()
            dist.destroy_process_group()


def run_peers(
    world: int,
    leader: Callable[[Peers], T],
    worker: Callable[..., Any],
    args: tuple = (),
) -> T:
    """Run ``leader(peers)`` here and ``worker(peers, *args)`` in ``world - 1`` fresh
    processes (``spawn``: ``worker`` and ``args`` must pickle), all in one group.

    Returns what ``leader`` returns. If a worker fails, the leader's next collective
    fails too, and this raises :class:`PeerError` naming the worker and its error;
    workers still running when the leader stops are terminated.
    """
    if world < 2:
        raise ValueError(f"run_peers needs at least 2 processes, got {world}")
    context = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory(prefix="teamdfa-peers-") as folder:
        url = "file://" + os.path.join(folder, "rendezvous")
        failures = context.SimpleQueue()
        # ``worker`` and ``args`` (a dataset built in memory: megabytes) go through a pipe
        # once a worker has started, not with the process: the spawn bootstrap writes its
        # arguments while it still holds the pipe's other end, so a worker that dies in
        # its bootstrap (a script without a ``__main__`` guard re-runs itself there) left
        # that write blocked for good.
        channels = [context.Pipe(duplex=False) for _ in range(1, world)]
        processes = [
            context.Process(
                target=_worker_main,
                args=(rank, world, url, failures, channels[rank - 1][0]),
                name=f"teamdfa-peer-{rank}",
                daemon=True,
            )
            for rank in range(1, world)
        ]
        for process in processes:
            process.start()
        for reader, _ in channels:
            reader.close()  # each worker holds its own end: a dead one breaks the pipe
        ok = False
        try:
            _wait_for(processes, failures, "ready")
            for process, (_, writer) in zip(processes, channels, strict=True):
                try:
                    writer.send((worker, args))
                except OSError:
                    _wait_for([process], failures, "loaded")  # names what happened to it
                    raise PeerError(f"{process.name} stopped reading its task") from None
                writer.close()
            _wait_for(processes, failures, "loaded")
            peers = Peers(0, world, url)
            try:
                result = leader(peers)
            except BaseException:
                peers.close(wait=False)
                raise
            peers.close()
            ok = True
            return result
        except Exception as error:
            # A collective that failed (RuntimeError) because a worker did: name the
            # worker's error. Any other error is the leader's own.
            if isinstance(error, RuntimeError) and not isinstance(error, PeerError):
                for process in processes:
                    process.join(timeout=5)
                if not failures.empty():
                    raise PeerError(failures.get()) from error
            raise
        finally:
            for _, writer in channels:
                writer.close()
            for process in processes:
                process.join(timeout=30 if ok else 0.1)
                if process.is_alive():
                    process.terminate()
                    process.join()


def _wait_for(processes, failures, stage: str) -> None:
    """Block until every process in ``processes`` reports ``stage`` (``"ready"``: it
    started; ``"loaded"``: it unpickled its task). A worker that fails or dies on the way
    is a :class:`PeerError` (else the leader would wait for it at the rendezvous until the
    timeout)."""
    waiting = {p.name for p in processes}
    while waiting:
        if not failures.empty():
            message = failures.get()
            done, _, name = message.partition(" ")
            if done in ("ready", "loaded"):
                if done == stage:
                    waiting.discard(name)
                continue
            raise PeerError(message)
        for process in processes:
            if process.name in waiting and process.exitcode is not None:
                when = "before it started" if stage == "ready" else "while loading its task"
                raise PeerError(
                    f"{process.name} exited with code {process.exitcode} {when} "
                    "(its error is printed above)"
                )
        time.sleep(0.02)


def _worker_main(rank, world, url, failures, channel) -> None:
    name = multiprocessing.current_process().name
    failures.put(f"ready {name}")
    try:
        worker, args = channel.recv()
        channel.close()
        failures.put(f"loaded {name}")
        peers = Peers(rank, world, url)
        try:
            worker(peers, *args)
        except BaseException:
            peers.close(wait=False)
            raise
        peers.close()
    except BaseException as error:  # report it to the leader, then exit non-zero
        failures.put(f"worker {rank} failed: {type(error).__name__}: {error}")
        raise SystemExit(1) from None
    # Done: skip the interpreter's teardown, in which torch's C++ threads could abort
    # ("terminate called without an active exception", seen once in four runs).
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)
