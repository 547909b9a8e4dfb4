"""``mpiexec -n P python -m engine fit``: the same fit on 1, 2 and 3 ranks; failures end all.

mpiexec comes with the ``mpich`` wheel in .venv (requirements.txt), beside the interpreter.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from engine import wire
from engine.fitting import model
from tests.support.synthetic import VIEW, sample_surface, wave_sequence

pytestmark = pytest.mark.mpi
ROOT = Path(__file__).resolve().parents[1]
MPIEXEC = Path(sys.executable).parent / "mpiexec"
S = model.Subject()
ARGS = ["--particles", "24", "--starts", "2", "--no-calibrate", "--quiet", "--threads", "1"]

if not MPIEXEC.exists():
    pytest.skip(f"mpiexec not found at {MPIEXEC} (pip install mpich, as requirements.txt "
                "does)", allow_module_level=True)


@pytest.fixture(scope="module")
def seq(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("mpi") / "seq.npz"
    clouds = [sample_surface(p, S, 400, seed=k, noise=0.004, viewpoint=VIEW)
              for k, p in enumerate(wave_sequence(5))]
    clouds[2] = clouds[2][:4]  # a skipped frame on the way
    pts = np.concatenate(clouds)
    offsets = np.concatenate([[0], np.cumsum([len(c) for c in clouds])]).astype(np.int64)
    np.savez(path, points=pts, offsets=offsets, viewpoints=VIEW[None])
    return path


def run(n: int, seq: Path, out: Path, *extra: str, env: dict | None = None):
    cmd = [sys.executable, "-m", "engine", "fit", str(seq), "--output", str(out),
           *ARGS, *extra]
    if n > 1:
        cmd = [str(MPIEXEC), "-n", str(n), *cmd]
    full_env = dict(os.environ, **(env or {}))
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env=full_env)


def fits(path: Path) -> list[dict]:
    with open(path, encoding="utf-8") as fh:
        return [r for r in wire.read(fh) if r["type"] in ("frame", "skip")]


@pytest.mark.parametrize("topology", ["global", "ring"])
def test_same_fit_on_one_two_and_three_ranks(seq, tmp_path, topology):
    ranks = (1, 2, 3) if topology == "global" else (1, 3)
    results = {}
    for n in ranks:
        out = tmp_path / f"n{n}.jsonl"
        r = run(n, seq, out, "--topology", topology)
        assert r.returncode == 0, r.stderr
        results[n] = fits(out)
        with open(out, encoding="utf-8") as fh:
            recs = list(wire.read(fh))
        assert recs[0]["type"] == "header" and recs[-1]["type"] == "end"
        assert recs[0]["settings"]["ranks"] == n
        assert sum(1 for x in recs if x["type"] == "header") == 1  # only rank 0 writes
    base = results[1]
    assert [x["type"] for x in base] == ["frame", "frame", "skip", "frame", "frame"]
    for n in ranks[1:]:
        assert len(results[n]) == len(base)
        for a, b in zip(base, results[n]):
            assert a["type"] == b["type"]
            if a["type"] == "frame":
                # to the last bit: every particle's arithmetic is independent of the split
                assert a["params"] == b["params"], (n, a["frame"])
                assert a["cost"] == b["cost"] and a["iterations"] == b["iterations"]


def test_a_rank_raising_mid_sequence_ends_the_job_with_valid_partial_output(seq, tmp_path):
    out = tmp_path / "fault.jsonl"
    r = run(2, seq, out, env={"HPSO_FAULT": "1:3"})
    assert r.returncode != 0
    assert "injected fault" in r.stderr and "rank 1" in r.stderr
    assert "Traceback" not in r.stderr
    with open(out, encoding="utf-8") as fh:
        recs = list(wire.read(fh))  # every line written is valid
    assert recs[0]["type"] == "header"
    assert [x["type"] for x in recs[1:]] == ["frame", "frame", "skip"]


def test_a_bad_input_under_mpi_fails_fast_with_its_message(tmp_path):
    r = run(2, tmp_path / "missing.npz", tmp_path / "o.jsonl")
    assert r.returncode != 0
    assert "missing.npz" in r.stderr and "Traceback" not in r.stderr


def test_chunks_in_a_pool_and_over_ranks_give_the_same_records(seq, tmp_path):
    a, b = tmp_path / "pool.jsonl", tmp_path / "ranks.jsonl"
    ra = run(1, seq, a, "--chunks", "2")
    rb = run(2, seq, b, "--chunks", "2")
    assert ra.returncode == 0, ra.stderr
    assert rb.returncode == 0, rb.stderr
    fa, fb = fits(a), fits(b)
    assert [x.get("frame") for x in fa] == [0, 1, 2, 3, 4]  # every frame once, in order
    assert [x["type"] for x in fa] == [x["type"] for x in fb]
    for x, y in zip(fa, fb):
        if x["type"] == "frame":
            assert x["params"] == y["params"]


def test_an_aborting_rank_flushes_then_waits_before_mpi_abort(monkeypatch):
    """MPICH's launcher can act on MPI_Abort before it has forwarded the rank's last stderr
    line (the user then sees only 'exit status 1'): the rank flushes, waits, then aborts."""
    from engine.fitting import comm as comm_mod

    events = []

    class FakeWorld:
        def Abort(self, code):  # noqa: N802 - mpi4py's name
            events.append(("abort", code))

    class Stream:
        def __init__(self, name):
            self.name = name

        def flush(self):
            events.append(("flush", self.name))

    monkeypatch.setattr(comm_mod.sys, "stderr", Stream("stderr"))
    monkeypatch.setattr(comm_mod.sys, "stdout", Stream("stdout"))
    monkeypatch.setattr(comm_mod.time, "sleep", lambda s: events.append(("sleep", s)))
    c = object.__new__(comm_mod.MPIComm)  # no MPI here: only the abort path
    c.comm = FakeWorld()
    c.abort(3)
    assert events[:2] == [("flush", "stderr"), ("flush", "stdout")]
    assert events[2] == ("sleep", comm_mod.MPIComm.ABORT_GRACE_SECONDS) and events[3] == ("abort", 3)
    assert comm_mod.MPIComm.ABORT_GRACE_SECONDS >= 0.2
