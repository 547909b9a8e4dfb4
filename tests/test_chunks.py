"""``fit --chunks``: a stretch whose bootstrap settles on a wrong pose is refitted from the
previous stretch's last pose (``engine.fitting.chunks.rejoin``).

On the sample, the second of two stretches starts (seed 0) with the right arm raised and
its bootstrap lost that arm for all 30 frames: 89 mm mean error against 12.4 mm fitted in
one stretch.  Rejoined, the chunked fit scores as the whole one does."""

from __future__ import annotations

from pathlib import Path

from engine.cli import fit
from engine.evaluation import score

ROOT = Path(__file__).resolve().parents[1]
WAVE = ROOT / "sample_scenes" / "wave"


def _mean_mm(path: Path) -> float:
    sc = score.score(score.load_fit(path), score.load_truth(WAVE / "truth.npz"), str(path))
    return sc.summary()["mean_mm"]


def test_a_lost_arm_at_a_join_is_refitted(tmp_path):
    out = tmp_path / "chunks.jsonl"
    assert fit.main([str(WAVE / "cloud.npz"), "--subject", str(WAVE / "subject.json"),
                     "--chunks", "2", "--threads", "1", "--quiet", "--output", str(out)]) == 0
    assert _mean_mm(out) < 16.0


def test_rejoin_keeps_a_stretch_that_joins_well():
    from engine.fitting import chunks

    job = chunks.Job(1, (5, 6, 7, 8), 1)
    before = [{"type": "frame", "cost": 0.006, "params": [0.0] * 24}] * 3
    recs = [{"type": "frame", "cost": 0.0085}] * 3  # within JOIN_RATIO: not refitted
    assert chunks.rejoin(None, job, recs, before, None, None) is recs
