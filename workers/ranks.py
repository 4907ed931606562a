"""Data-parallel student ranks: N processes on this machine, or N Ray actors, training one student together.

The caller (``caesar fit``, ``caesar train``'s loop) is not a rank: it asks every rank to train one store epoch,
and gets back the epoch's log with rank 0's weights, from which it validates, writes checkpoints, the EMA teacher
and TensorBoard. Rank 0 writes the mid-epoch state (every rank's position) into the run folder. Each rank opens
the store epoch itself and reads its shard of the units; the ranks form one torch.distributed group (gloo on the
CPU, NCCL on CUDA) whose address rank 0 picks. A rank that dies ends the others and fails the call: restart with
the same run folder, with any number of ranks, and the epoch resumes from the last state without repeating or
skipping a pair.
"""

from __future__ import annotations

import multiprocessing
import socket
import traceback
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from typing import Any, NoReturn

import torch

from pipeline.archives import open_archive
from pipeline.fcgf import ResUNetBN2C
from pipeline.segmentation.base import make_segmenter
from pipeline.student.collectives import init_group, leave_group
from pipeline.student.trainer import StudentConfig, StudentEpochLog, StudentTrainer
from schemas.jobs import JobSpec
from workers.actors import job_cache
from workers.store import open_store


class RankFailure(RuntimeError):
    """A rank died or raised; the message names the rank and its error."""


@dataclass(frozen=True)
class RankSetup:
    """What every rank builds itself from: the labeling job's archive, segmenter and scan cache, the recipe."""

    spec: JobSpec
    out: str
    config: StudentConfig
    device: str = "cpu"
    threads: int = 1  # torch threads per rank


class RankWorker:
    """One rank: its trainer (a member of the joined group), the segmenter and scan cache SPD reads."""

    def __init__(self, setup: RankSetup, rank: int, world_size: int, device: str) -> None:
        spec = setup.spec
        self.rank = rank
        self.archive = open_archive(spec.dataset, spec.archive_root)
        seg = spec.segmenter
        self.segmenter = make_segmenter(seg.name, seg.checkpoint, device) if seg is not None else None
        self.cache = job_cache(spec, self.segmenter, setup.config.fcgf.voxel_size)
        dim = getattr(self.segmenter, "embedding_dim", None)
        self.trainer = StudentTrainer(self.archive, setup.out, setup.config, dim, device, rank, world_size)

    def state(self) -> tuple[int, dict[str, Any] | None]:
        """(last finished epoch, rank 0's student weights on the CPU; None on the other ranks)."""
        weights = {k: v.cpu() for k, v in self.trainer.student.state_dict().items()} if self.rank == 0 else None
        return self.trainer.epoch_done, weights

    def train_epoch(
        self, student_epoch: int, store_uri: str, store_epoch: int, use_spd: bool
    ) -> tuple[StudentEpochLog, int, dict[str, Any] | None]:
        labels = open_store(store_uri).epoch(store_epoch)
        log = self.trainer.train_epoch(
            student_epoch, labels.units(), labels.read_unit, self.segmenter, use_spd, cache=self.cache
        )
        assert log is not None  # no early stop was requested
        return (log, *self.state())


def rank_device(device: str, rank: int) -> str:
    """A local rank's device: ``cuda`` spreads the ranks over the visible GPUs, anything else is kept."""
    if device == "cuda":
        return f"cuda:{rank % max(torch.cuda.device_count(), 1)}"
    return device


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("", 0))
        return int(s.getsockname()[1])


class _Ranks:
    """The caller's side of the ranks: the last finished epoch and a copy of rank 0's student."""

    world_size: int

    def __init__(self, setup: RankSetup) -> None:
        self.student = ResUNetBN2C(setup.config.fcgf)
        self.epoch_done = -1

    def _update(self, epoch_done: int, weights: dict[str, Any] | None) -> None:
        self.epoch_done = epoch_done
        assert weights is not None  # rank 0's answer carries them
        self.student.load_state_dict(weights)


def _serve(setup: RankSetup, rank: int, world_size: int, init_method: str, conn: Connection) -> None:
    """A local rank's process: join the group, then answer ("train", args) until ("stop",)."""
    torch.set_num_threads(setup.threads)
    try:
        device = rank_device(setup.device, rank)
        own_gpu = torch.cuda.is_available() and torch.cuda.device_count() >= world_size
        init_group(init_method, rank, world_size, device, own_gpu)
        worker = RankWorker(setup, rank, world_size, device)
        conn.send(("ok", worker.state()))
        while (message := conn.recv())[0] == "train":
            conn.send(("ok", worker.train_epoch(*message[1])))
        leave_group()
    except BaseException:
        conn.send(("error", traceback.format_exc()))
        raise


class LocalRanks(_Ranks):
    """``world_size`` rank processes on this machine (spawned; one torch thread each by default)."""

    def __init__(self, setup: RankSetup, world_size: int) -> None:
        super().__init__(setup)
        self.world_size = world_size
        context = multiprocessing.get_context("spawn")
        init_method = f"tcp://127.0.0.1:{free_port()}"
        self.conns: list[Connection] = []
        self.processes: list[BaseProcess] = []
        for rank in range(world_size):
            parent, child = context.Pipe()
            process = context.Process(
                target=_serve, args=(setup, rank, world_size, init_method, child), name=f"student-rank-{rank}"
            )
            process.start()
            self.conns.append(parent)
            self.processes.append(process)
        self._update(*self._answers()[0])

    @property
    def pids(self) -> list[int | None]:
        return [p.pid for p in self.processes]

    def train_epoch(self, student_epoch: int, store_uri: str, store_epoch: int, use_spd: bool) -> StudentEpochLog:
        for conn in self.conns:
            conn.send(("train", (student_epoch, store_uri, store_epoch, use_spd)))
        log, *state = self._answers()[0]
        self._update(*state)
        return log

    def _answers(self) -> list[Any]:
        """Every rank's answer; a rank that raised or died ends all of them."""
        answers: dict[int, Any] = {}
        while len(answers) < self.world_size:
            sentinels = {p.sentinel: r for r, p in enumerate(self.processes)}
            ready = wait([*(c for r, c in enumerate(self.conns) if r not in answers), *sentinels])
            for handle in ready:
                if handle in sentinels:
                    rank = sentinels[handle]
                    if rank not in answers and not self.conns[rank].poll():
                        self._died(rank)
                    continue
                assert isinstance(handle, Connection)
                rank = self.conns.index(handle)
                try:
                    status, value = handle.recv()
                except (EOFError, OSError):  # the rank's end closed: it died
                    self._died(rank)
                if status != "ok":
                    self.close()
                    raise RankFailure(f"student rank {rank} failed:\n{value}")
                answers[rank] = value
        return [answers[r] for r in range(self.world_size)]

    def _died(self, rank: int) -> NoReturn:
        self.processes[rank].join(timeout=10)
        code = self.processes[rank].exitcode
        self.close()
        raise RankFailure(f"student rank {rank} exited with {code}; the other ranks were ended")

    def close(self) -> None:
        for conn, process in zip(self.conns, self.processes, strict=True):
            if process.is_alive():
                try:
                    conn.send(("stop",))
                except OSError:
                    pass
        for process in self.processes:
            process.join(timeout=10)
            if process.is_alive():
                process.kill()
                process.join()


class RayRanks(_Ranks):
    """``world_size`` rank actors on the connected Ray (one CPU, ``gpus_per_worker`` GPUs each); rank 0's actor
    picks the group's address on its node."""

    def __init__(self, setup: RankSetup, world_size: int, gpus_per_worker: float = 0.0) -> None:
        import ray

        super().__init__(setup)
        self.world_size = world_size
        actor: Any = ray.remote(_RankActor).options(num_cpus=1, num_gpus=gpus_per_worker)
        self.actors: list[Any] = [actor.remote() for _ in range(world_size)]
        init_method = ray.get(self.actors[0].address.remote())
        own_gpu = gpus_per_worker >= 1  # fractional GPUs share a card: gloo
        started = [a.start.remote(setup, r, world_size, init_method, own_gpu) for r, a in enumerate(self.actors)]
        self._update(*self._get(started)[0])

    def train_epoch(self, student_epoch: int, store_uri: str, store_epoch: int, use_spd: bool) -> StudentEpochLog:
        calls = [a.train_epoch.remote(student_epoch, store_uri, store_epoch, use_spd) for a in self.actors]
        log, *state = self._get(calls)[0]
        self._update(*state)
        return log

    def _get(self, refs: list[Any]) -> list[Any]:
        import ray

        try:
            return list(ray.get(refs))
        except (ray.exceptions.RayActorError, ray.exceptions.RayTaskError) as error:
            self.close()
            raise RankFailure(f"a student rank failed: {error}") from None

    def close(self) -> None:
        import ray

        for actor in self.actors:
            ray.kill(actor)


class _RankActor:
    """A Ray actor around one RankWorker (Ray sets the GPUs it sees: ``cuda`` is its own card)."""

    def address(self) -> str:
        import ray

        return f"tcp://{ray.util.get_node_ip_address()}:{free_port()}"

    def start(
        self, setup: RankSetup, rank: int, world_size: int, init_method: str, own_gpu: bool
    ) -> tuple[int, dict[str, Any] | None]:
        torch.set_num_threads(setup.threads)
        device = "cuda:0" if setup.device.startswith("cuda") else setup.device
        init_group(init_method, rank, world_size, device, own_gpu)
        self.worker = RankWorker(setup, rank, world_size, device)
        return self.worker.state()

    def train_epoch(
        self, student_epoch: int, store_uri: str, store_epoch: int, use_spd: bool
    ) -> tuple[StudentEpochLog, int, dict[str, Any] | None]:
        return self.worker.train_epoch(student_epoch, store_uri, store_epoch, use_spd)


Ranks = LocalRanks | RayRanks


def start_ranks(
    setup: RankSetup, processes: int = 1, ray_workers: int | None = None, gpus_per_worker: float = 0.0
) -> Ranks | None:
    """Ray actors when ``ray_workers`` is given (Ray connected), local processes when ``processes`` > 1, else
    None (the caller trains in its own process)."""
    if ray_workers is not None:
        return RayRanks(setup, ray_workers, gpus_per_worker)
    if processes > 1:
        return LocalRanks(setup, processes)
    return None
