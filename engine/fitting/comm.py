"""One communicator interface, serial or MPI, so the fitter has one code path.

``get_comm()`` returns an ``MPIComm`` only when the process was started by ``mpiexec``
(or another MPI launcher) with more than one rank AND mpi4py imports; otherwise a
``SerialComm``, silently.  mpi4py is never imported in a plain run: importing it
initialises MPI, which is slow and can print launcher warnings.

What crosses ranks (the paper's Section 5): once per frame the frame's points (rank 0
reads, everyone receives); once per iteration the global best by an allreduce with
MINLOC on (cost, global particle index) -- 16 bytes -- then that particle's position
broadcast from its owner -- 24 float64 = 192 bytes; the phase-end decision is taken on
rank 0 and broadcast (1 byte).  The ring topology instead gathers every personal best.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

# Environment variables MPI launchers set (MPICH/Hydra, Open MPI, Slurm's PMI2/PMIx).
_SIZE_VARS = ("PMI_SIZE", "OMPI_COMM_WORLD_SIZE", "PMIX_SIZE", "MPI_LOCALNRANKS")


def split(n: int, size: int, rank: int) -> tuple[int, int]:
    """Global particle range [start, stop) of ``rank``: as even as ``size`` allows."""
    base, extra = divmod(n, size)
    start = rank * base + min(rank, extra)
    return start, start + base + (1 if rank < extra else 0)


def owner_of(pid: int, n: int, size: int) -> int:
    """The rank whose ``split`` range holds global particle ``pid``."""
    base, extra = divmod(n, size)
    if pid < extra * (base + 1):
        return pid // (base + 1)
    return extra + (pid - extra * (base + 1)) // base


class SerialComm:
    """A communicator of one: every collective is the identity."""

    rank = 0
    size = 1
    is_mpi = False

    def __init__(self) -> None:
        self.comm_seconds = 0.0
        self.bytes_sent = 0

    def bcast(self, obj: object, root: int = 0) -> object:
        return obj

    def bcast_array(self, arr: np.ndarray | None, root: int = 0) -> np.ndarray:
        assert arr is not None
        return arr

    def global_best(self, local_f: float, local_pid: int, local_x: np.ndarray,
                    n_total: int) -> tuple[float, int, np.ndarray]:
        """(cost, global index, position) of the best particle over all ranks.

        ``n_total`` is the whole swarm's size (the split tells which rank owns a pid).
        """
        return float(local_f), int(local_pid), local_x

    def allgather_rows(self, rows: np.ndarray) -> np.ndarray:
        """Concatenate every rank's rows in rank order (= global index order)."""
        return rows

    def decide(self, flag: bool) -> bool:
        """Rank 0's decision, seen by every rank."""
        return bool(flag)

    def gather(self, obj: object, root: int = 0) -> list | None:
        """Every rank's ``obj`` in rank order on ``root`` (None elsewhere)."""
        return [obj]

    def send(self, obj: object, dest: int, tag: int = 0) -> None:
        raise RuntimeError("a communicator of one has no other rank to send to")

    def recv(self, source: int, tag: int = 0) -> object:
        raise RuntimeError("a communicator of one has no other rank to receive from")

    def barrier(self) -> None:
        pass

    def abort(self, code: int = 1) -> None:
        raise SystemExit(code)


class MPIComm(SerialComm):
    """mpi4py's COMM_WORLD behind the same interface (timings kept for the benchmark)."""

    is_mpi = True

    def __init__(self, comm) -> None:  # comm: mpi4py.MPI.Comm
        super().__init__()
        from mpi4py import MPI

        self._MPI = MPI
        self.comm = comm
        self.rank = comm.Get_rank()
        self.size = comm.Get_size()
        # MPI_DOUBLE_INT's layout: struct {double; int} padded to 16 bytes.
        pair = np.dtype([("f", "<f8"), ("i", "<i4")], align=True)
        if pair.itemsize != MPI.DOUBLE_INT.Get_extent()[1]:
            raise RuntimeError("MPI_DOUBLE_INT layout differs from numpy's aligned pair")
        self._pair_in = np.zeros(1, dtype=pair)
        self._pair_out = np.zeros(1, dtype=pair)

    def bcast(self, obj: object, root: int = 0) -> object:
        t = time.perf_counter()
        out = self.comm.bcast(obj, root=root)
        self.comm_seconds += time.perf_counter() - t
        return out

    def bcast_array(self, arr: np.ndarray | None, root: int = 0) -> np.ndarray:
        """Broadcast an array of any shape/dtype: metadata by pickle, data as a buffer."""
        t = time.perf_counter()
        meta = (arr.shape, arr.dtype.str) if self.rank == root else None
        shape, dtype = self.comm.bcast(meta, root=root)
        buf = np.ascontiguousarray(arr) if self.rank == root else np.empty(shape, dtype)
        self.comm.Bcast(buf, root=root)
        if self.rank == root:
            self.bytes_sent += buf.nbytes * (self.size - 1)
        self.comm_seconds += time.perf_counter() - t
        return buf

    def global_best(self, local_f: float, local_pid: int, local_x: np.ndarray,
                    n_total: int) -> tuple[float, int, np.ndarray]:
        MPI = self._MPI
        t = time.perf_counter()
        # MINLOC on (cost, global index) as MPI_DOUBLE_INT buffers (no pickling): ties go
        # to the lower index, as argmin does serially.  An empty share reports +inf.
        self._pair_in["f"] = local_f
        self._pair_in["i"] = local_pid
        self.comm.Allreduce([self._pair_in, MPI.DOUBLE_INT], [self._pair_out, MPI.DOUBLE_INT],
                            op=MPI.MINLOC)
        f, pid = float(self._pair_out["f"][0]), int(self._pair_out["i"][0])
        owner = owner_of(pid, n_total, self.size)
        x = np.ascontiguousarray(local_x, dtype=np.float64) if self.rank == owner \
            else np.empty(local_x.shape[-1], np.float64)
        self.comm.Bcast(x, root=owner)
        # MINLOC: one (double, int) pair, 16 bytes with padding, per rank.
        self.bytes_sent += 16 + (x.nbytes * (self.size - 1) if self.rank == owner else 0)
        self.comm_seconds += time.perf_counter() - t
        return float(f), int(pid), x

    def allgather_rows(self, rows: np.ndarray) -> np.ndarray:
        t = time.perf_counter()
        rows = np.ascontiguousarray(rows)
        counts = self.comm.allgather(rows.shape[0])
        width = int(np.prod(rows.shape[1:], dtype=np.int64))
        out = np.empty((sum(counts),) + rows.shape[1:], dtype=rows.dtype)
        self.comm.Allgatherv(rows, [out, [c * width for c in counts]])
        self.bytes_sent += rows.nbytes * (self.size - 1)
        self.comm_seconds += time.perf_counter() - t
        return out

    def decide(self, flag: bool) -> bool:
        t = time.perf_counter()
        buf = np.array([bool(flag) if self.rank == 0 else False], dtype=np.bool_)
        self.comm.Bcast(buf, root=0)
        if self.rank == 0:
            self.bytes_sent += self.size - 1
        self.comm_seconds += time.perf_counter() - t
        return bool(buf[0])

    def gather(self, obj: object, root: int = 0) -> list | None:
        return self.comm.gather(obj, root=root)

    def send(self, obj: object, dest: int, tag: int = 0) -> None:
        self.comm.send(obj, dest=dest, tag=tag)

    def recv(self, source: int, tag: int = 0) -> object:
        return self.comm.recv(source=source, tag=tag)

    def barrier(self) -> None:
        self.comm.Barrier()

    # How long an aborting rank waits after flushing its last words.  MPICH's launcher
    # reads a rank's stderr and its abort call on separate channels; on a busy machine it
    # acted on the abort first and the rank's one-line error never reached mpiexec's
    # stderr (the user saw only "exit status 1").
    ABORT_GRACE_SECONDS = 0.5

    def abort(self, code: int = 1) -> None:
        sys.stderr.flush()
        sys.stdout.flush()
        time.sleep(self.ABORT_GRACE_SECONDS)
        self.comm.Abort(code)


def launched_by_mpi() -> int:
    """The world size an MPI launcher announced in the environment (1 if none)."""
    for var in _SIZE_VARS:
        val = os.environ.get(var)
        if val and val.isdigit():
            return int(val)
    return 1


def get_comm() -> SerialComm:
    """MPIComm under mpiexec with size > 1 and mpi4py importable, else SerialComm."""
    if launched_by_mpi() <= 1:
        return SerialComm()
    try:
        from mpi4py import MPI
    except ImportError:
        return SerialComm()
    world = MPI.COMM_WORLD
    if world.Get_size() <= 1:
        return SerialComm()
    return MPIComm(world)
