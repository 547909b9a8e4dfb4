"""Cost-kernel throughput: point-limb distances per second, numba kernel vs numpy reference.

    .venv/bin/python bench/bench_kernels.py [--particles 100] [--points 1000] [--repeat 200]

Prints, for each cost kind, the data->model kernel's point-limb distances per second with
1 and 2 numba threads, the numpy reference's (tests/support/naive.py), their ratio, and the time
of one whole ``engine.fitting.cost.evaluate`` call (FK + data->model + model->data) for the swarm.
The cloud is the model's own visible surface from one sensor (rendered by tests/support/naive.py)
with 1 cm noise; the poses are random around it.  Best of ``--repeat`` timed calls (after a
warm-up) so other processes on the machine disturb it less; the median is printed too.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numba
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from engine import skeleton as sk  # noqa: E402
from engine.calibration import kernel as calib_kernel  # noqa: E402
from engine.fitting import cost, fk_kernel, model
from tests.support import naive  # noqa: E402


def timed(fn, repeat):
    fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times), float(np.median(times))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=100)
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=200)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    subject = model.Subject()
    truth = model.CANONICAL.copy()
    truth[:3] = [0.0, 0.0, 0.9]
    truth[sk.dof_index("l_elbow_rx")] = 60.0
    view = np.array([0.3, -2.6, 1.3])
    cloud = naive.render_model_cloud(truth, subject, view, args.points, rng, noise=0.01)
    frame = cost.prepare_frame(cloud.astype(np.float32), view[None], max_points=args.points)
    n, p, nl = frame.n, args.particles, model.N_LIMB
    params = model.clip(truth + rng.normal(0, 1, (p, model.N_DOF)) * np.where(
        np.arange(model.N_DOF) < 3, 0.05, 10.0))
    a64, b64 = model.segments(params, subject)
    a, b = a64.astype(np.float32), b64.astype(np.float32)
    radii = subject.radii.astype(np.float32)
    pairs = p * n * nl
    print(f"cloud {n} points, {p} particles, {nl} limbs: {pairs:,} point-limb distances per call; "
          f"numba {numba.__version__}, {numba.config.NUMBA_NUM_THREADS} threads available")
    for kind in ("cylinder", "endpoints"):
        ref_t, _ = timed(lambda kind=kind: naive.data_to_model(a, b, radii, frame.points, kind), max(3, args.repeat // 50))
        ref_rate = pairs / ref_t
        print(f"[{kind}] numpy reference: {ref_rate:.3g} distances/s ({ref_t * 1e3:.1f} ms/call)")
        settings = cost.CostSettings(kind=kind)
        for threads in (1, 2):
            numba.set_num_threads(threads)
            best, med = timed(lambda kind=kind: cost.kernel_data_to_model(a, b, radii, frame.px, frame.py,
                                                                  frame.pz, kind=kind), args.repeat)
            ev_best, ev_med = timed(lambda s=settings: cost.evaluate(params, subject, frame, s), args.repeat)
            print(f"[{kind}] kernel, {threads} thread(s): {pairs / best:.3g} distances/s "
                  f"(median {pairs / med:.3g}), x{ref_t / best:.0f} the reference; "
                  f"evaluate(): {ev_best * 1e3:.3f} ms/call (median {ev_med * 1e3:.3f})")
    numba.set_num_threads(1)
    np_fk, _ = timed(lambda: model.segments(params, subject), max(3, args.repeat // 10))
    nb_fk, _ = timed(lambda: fk_kernel.segments(params, subject.lengths), args.repeat)
    print(f"FK of {p} particles, 1 thread: numpy model.segments {np_fk * 1e3:.3f} ms, "
          f"numba fk_kernel.segments {nb_fk * 1e3:.3f} ms (inside evaluate() it is fused)")
    # The calibration's data term (engine.calibration.kernel): 6 frames x 400 points x 11
    # segments, the size one residual evaluation of the joint fit measures.
    kf, npts, ns = 6, 400, 11
    cpts = rng.normal(0.0, 0.3, (kf, npts, 3))
    cax = rng.normal(size=(kf, ns, 3))
    cax /= np.linalg.norm(cax, axis=2, keepdims=True)
    chd = rng.normal(0.0, 0.2, (kf, ns, 3))
    clen, crad = rng.uniform(0.05, 0.5, ns), rng.uniform(0.02, 0.15, ns)
    clo, chi = np.arange(ns) % 2 == 0, np.arange(ns) % 3 == 0
    cx, cy, cz = (np.ascontiguousarray(cpts[..., c]) for c in range(3))
    ref_c, _ = timed(lambda: naive.calib_data_distances(cpts, cax, chd, clen, crad, clo, chi,
                                                         0.002), max(3, args.repeat // 10))
    for threads in (1, 2):
        numba.set_num_threads(threads)
        ker_c, _ = timed(lambda: calib_kernel.data_distances(cx, cy, cz, cax, chd, clen, crad,
                                                             clo, chi, 0.002), args.repeat)
        print(f"calibration data term ({kf}x{npts}x{ns}), {threads} thread(s): kernel "
              f"{ker_c * 1e3:.3f} ms, numpy reference {ref_c * 1e3:.3f} ms, x{ref_c / ker_c:.1f}")
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    print(f"threading layer: {numba.threading_layer()}")


if __name__ == "__main__":
    main()
