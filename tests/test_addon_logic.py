"""The add-on's bpy-free logic: engine argument lists, the JSONL stream reader, the engine
process wrapper (with a fake engine), the rig's data against the engine's FK, cloud reading."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import time
import zipfile
from pathlib import Path

import numpy as np
import psutil
import pytest

from engine import skeleton as sk
from engine import wire
from engine.fitting import model
from hpso_addon.core import client, commands, requirements, rig
from hpso_addon.core import cloud as cloud_io
from hpso_addon.core.engine_link import ENGINE_ROOT

ROOT = Path(__file__).resolve().parents[1]


# -- argument lists ------------------------------------------------------------------------
def test_engine_command_minimal():
    cmd = commands.engine_command("/py", "in.npz", "out.jsonl")
    assert cmd == ["/py", "-m", "engine", "fit", "in.npz", "--output", "out.jsonl"]


def test_engine_command_every_option_and_mpi():
    opts = commands.FitOptions(subject="s.json", particles=40, seed=7, cost="endpoints", flat=True,
                             viewpoint=(0, -2.5, 1.25), threads=2, frames=(3, 9), init="p.json")
    cmd = commands.engine_command("/py", Path("a b/in.npz"), "o.jsonl", opts, ranks=4,
                                mpiexec="/bin/mpiexec")
    assert cmd[:3] == ["/bin/mpiexec", "-n", "4"]
    assert cmd[3:9] == ["/py", "-m", "engine", "fit", "a b/in.npz", "--output"]
    tail = cmd[10:]
    assert tail == ["--subject", "s.json", "--particles", "40", "--seed", "7", "--cost",
                    "endpoints", "--flat", "--viewpoint=0.0,-2.5,1.25", "--threads", "2",
                    "--frames", "3:9", "--init", "p.json"]
    assert all(isinstance(a, str) for a in cmd)  # an argument list, never a shell string


@pytest.mark.parametrize("kwargs", [{"cost": "nearest"}, {"particles": 0},
                                    {"viewpoint": (1.0, 2.0)}])
def test_engine_command_rejects_bad_options(kwargs):
    with pytest.raises(ValueError):
        commands.engine_command("/py", "i", "o", commands.FitOptions(**kwargs))


def test_calibrate_command_and_one_number_format():
    cmd = commands.calibrate_command("/py", "in.npz", "out.json", viewpoint=(0, -2, 0.5),
                                     seed=3, threads=1, parent_watch=True)
    assert cmd == ["/py", "-m", "engine", "calibrate", "in.npz", "--output", "out.json",
                   "--seed", "3", "--viewpoint=0.0,-2.0,0.5", "--threads", "1",
                   "--parent-watch"]
    with pytest.raises(ValueError):
        commands.calibrate_command("/py", "i", "o", viewpoint=(1.0, 2.0))
    # fit and calibrate spell a viewpoint alike, and it reads back as the very floats
    view = (0.1 + 0.2, -1 / 3, 1e-17)
    fit = commands.engine_command("/py", "i", "o", commands.FitOptions(viewpoint=view))
    cal = commands.calibrate_command("/py", "i", "o", viewpoint=view)
    text = next(a for a in fit if a.startswith("--viewpoint="))
    assert text == next(a for a in cal if a.startswith("--viewpoint="))
    assert tuple(float(v) for v in text.partition("=")[2].split(",")) == view


def test_a_negative_viewpoint_reaches_the_engine_as_a_value():
    from engine.cli import fit as fit_cli

    cmd = commands.engine_command("/py", "i", "o", commands.FitOptions(viewpoint=(-1.5, -2, 1)))
    args = fit_cli.build_parser().parse_args(cmd[4:])
    assert args.viewpoint == "-1.5,-2.0,1.0"


def test_engine_pins_come_from_requirements_txt(tmp_path):
    pinned = dict(line.split("==") for line in requirements.pins())
    text = (ROOT / "requirements.txt").read_text()
    for name, version in pinned.items():
        assert f"{name}=={version}" in text
    assert requirements.install_args().startswith("numba==")
    req = tmp_path / "requirements.txt"
    req.write_text('# c\nnumpy==1.0; python_version < "3.13"  # old\n'
                   "numpy==2.0; python_version >= '3.13'\nscipy==3\n")
    assert requirements.pins(("numpy", "scipy", "plyfile"), path=req, python=(3, 11)) == [
        "numpy==1.0", "scipy==3", "plyfile"]
    assert requirements.pins(("numpy",), path=req, python=(3, 13)) == ["numpy==2.0"]
    assert requirements.pins(("numpy",), path=tmp_path / "none.txt") == ["numpy"]


def test_engine_env_puts_this_engine_first():
    env = client.engine_env({"PYTHONPATH": "/elsewhere"})
    assert env["PYTHONPATH"].split(":")[0] == str(ENGINE_ROOT)
    assert (ENGINE_ROOT / "engine" / "skeleton.py").exists()


def test_bpy_free_modules_import_without_bpy():
    code = ("import sys; sys.modules['bpy'] = None; sys.modules['mathutils'] = None; "
            "import hpso_addon, hpso_addon.core.client, hpso_addon.core.cloud, hpso_addon.core.rig; "
            "assert 'numba' not in sys.modules, 'numba leaked into the add-on'")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)


def test_check_python(tmp_path):
    assert client.check_python(sys.executable) is None  # numba is in the venv
    assert "not found" in client.check_python(str(tmp_path / "no-python"))
    # A Python where numba does not import gets the one-line fix with the pinned install.
    fake = tmp_path / "python-without-numba"
    fake.write_text(f"#!{sys.executable}\nimport sys\nsys.modules['numba'] = None\n"
                    "exec(sys.argv[2])\n")
    fake.chmod(0o755)
    msg = client.check_python(str(fake))
    assert msg is not None and "\n" not in msg
    assert f'"{fake}" -m pip install numba==0.68.1' in msg


# -- the JSONL follower --------------------------------------------------------------------
def _frame(n: int) -> dict:
    return {"type": "frame", "frame": n, "index": n, "joints": {"root": [0.0, 0.0, float(n)]},
            "params": [0.0] * 24, "cost": 0.5, "iterations": 3, "seconds": 0.01}


def test_follower_holds_partial_lines_and_drops_a_torn_end(tmp_path):
    path = tmp_path / "o.jsonl"
    f = client.JsonlFollower(path)
    assert f.poll() == []  # not created yet
    line = wire.encode(_frame(1)) + "\n"
    with open(path, "w") as fh:
        fh.write(line[:20])
        fh.flush()
        assert f.poll() == []  # half a line: wait for the rest
        fh.write(line[20:] + wire.encode(_frame(2))[:15])
        fh.flush()
        got = f.poll()
        assert [r["frame"] for r in got] == [1]
    assert f.poll(final=True) == []  # the writer died mid-line: dropped, not an error
    f.close()


def test_follower_reports_a_bad_middle_line(tmp_path):
    path = tmp_path / "o.jsonl"
    path.write_text(wire.encode(_frame(1)) + "\n{oops\n" + wire.encode(_frame(3)) + "\n")
    recs = client.read_jsonl(path)
    assert [r["type"] for r in recs] == ["frame", "error", "frame"]
    assert "line 2" in recs[1]["message"]


# -- the process wrapper, with a fake engine -----------------------------------------------
FAKE = textwrap.dedent("""
    import json, sys, time
    out, n, delay, mode = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
    sys.path.insert(0, {root!r})
    from engine import wire
    with open(out, "w") as fh:
        wire.write(fh, {{"type": "header", "version": 1, "dofs": [], "joints": [], "limbs": [],
                        "lengths": {{}}, "radii": {{}}, "frames_total": n}})
        for i in range(n):
            time.sleep(delay)
            wire.write(fh, {{"type": "frame", "frame": i + 1, "index": i,
                             "joints": {{"root": [0, 0, i]}}, "params": [0] * 24,
                             "cost": 0.1 * i, "iterations": 5, "seconds": delay}})
            if mode == "fail" and i == 1:
                print("progress line", file=sys.stderr)
                print("seq.npz, frame 3: all points are NaN", file=sys.stderr)
                sys.exit(3)
            if mode == "torn" and i == 1:
                fh.write('{{"type": "frame", "fr'); fh.flush(); sys.exit(1)
""")


@pytest.fixture
def fake_engine(tmp_path):
    script = tmp_path / "fake_engine.py"
    script.write_text(FAKE.format(root=str(ROOT)))

    def make(n, delay, mode="ok"):
        out = tmp_path / "out.jsonl"
        return client.EngineRun([sys.executable, str(script), str(out), str(n), str(delay), mode],
                                out).start()
    return make


def test_records_stream_while_the_engine_runs(fake_engine):
    run = fake_engine(5, 0.25)
    seen, first_at = [], None
    t0 = time.monotonic()
    while run.is_running or run.pending():
        for rec in run.poll():
            if rec["type"] == "frame" and first_at is None:
                first_at = time.monotonic() - t0
            seen.append(rec)
        time.sleep(0.02)
    assert [r["type"] for r in seen] == ["header"] + ["frame"] * 5
    assert first_at is not None and first_at < 1.0  # the first frame came long before the end
    assert run.returncode == 0


def test_cancel_kills_the_engine_and_keeps_lines(fake_engine):
    run = fake_engine(100, 0.1)
    frames = []
    while len(frames) < 3:
        frames += [r for r in run.poll() if r["type"] == "frame"]
        time.sleep(0.02)
    pid = run.process.pid
    t0 = time.monotonic()
    run.cancel()
    assert time.monotonic() - t0 < 5
    assert not run.is_running and run.returncode is not None and run.returncode != 0
    assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    frames += [r for r in run.poll() if r["type"] == "frame"]
    assert 3 <= len(frames) < 100 and [r["frame"] for r in frames] == list(range(1, len(frames) + 1))


def test_failure_message_is_the_engine_stderr_line(fake_engine):
    run = fake_engine(5, 0.01, "fail")
    assert run.wait(10)
    frames = [r for r in run.poll() if r["type"] == "frame"]
    assert len(frames) == 2
    assert run.returncode == 3
    assert run.error_message() == "seq.npz, frame 3: all points are NaN"


FAKE_MPIEXEC = textwrap.dedent("""\
    #!{python}
    # What MPICH's mpiexec does when a rank dies: the rank's own line and MPICH's MPI_Abort
    # echo on stderr, the launcher's banner on stdout, written just before it exits.
    import sys
    print("[rank 1] internal error: RuntimeError: injected fault", file=sys.stderr)
    print("Abort(1) on node 1 (rank 1 in comm 0): application called "
          "MPI_Abort(MPI_COMM_WORLD, 1) - process 1", file=sys.stderr)
    if sys.argv[1] == "banner":
        print("")
        print("=" * 83)
        print("=   BAD TERMINATION OF ONE OF YOUR APPLICATION PROCESSES")
        print("=   PID 7244 RUNNING AT vm")
        print("=   EXIT CODE: 9")
        print("=   CLEANING UP REMAINING PROCESSES")
        print("=   YOU CAN IGNORE THE BELOW CLEANUP MESSAGES")
        print("=" * 83)
        print("YOUR APPLICATION TERMINATED WITH THE EXIT STRING: Killed (signal 9)")
        print("This typically refers to a problem with your application.")
        print("Please see the FAQ page for debugging suggestions")
    sys.exit(9)
""")


@pytest.mark.parametrize("kind", ["banner", "quiet"])
def test_failure_message_keeps_what_mpiexec_printed(tmp_path, kind):
    """The launcher's stdout is kept (the records travel in the output file, not there),
    and its last lines join the engine's own line in the error the user sees."""
    launcher = tmp_path / "mpiexec"
    launcher.write_text(FAKE_MPIEXEC.format(python=sys.executable))
    launcher.chmod(0o755)
    run = client.EngineRun([str(launcher), kind], tmp_path / "out.jsonl").start()
    assert run.wait(10)
    msg = run.error_message()
    # The rank's line, not MPICH's echo of MPI_Abort after it.
    assert msg.startswith("[rank 1] internal error: RuntimeError: injected fault"), msg
    assert "MPI_Abort" not in msg
    if kind == "banner":
        assert msg.endswith("; mpiexec said: BAD TERMINATION OF ONE OF YOUR APPLICATION "
                            "PROCESSES | PID 7244 RUNNING AT vm | EXIT CODE: 9 | YOUR "
                            "APPLICATION TERMINATED WITH THE EXIT STRING: Killed (signal 9)"), msg
        assert "BAD TERMINATION" in run.stdout_text
    else:
        assert msg == "[rank 1] internal error: RuntimeError: injected fault"
        assert run.stdout_text == ""


def test_torn_last_line_is_tolerated(fake_engine):
    run = fake_engine(5, 0.01, "torn")
    assert run.wait(10)
    recs = run.poll()
    assert [r["type"] for r in recs] == ["header", "frame", "frame"]


def test_replay_of_an_earlier_file(tmp_path):
    path = tmp_path / "old.jsonl"
    path.write_text("".join(wire.encode(_frame(i)) + "\n" for i in range(4)))
    run = client.EngineRun(None, path).start()
    assert run.wait(5)
    assert [r["frame"] for r in run.poll()] == [0, 1, 2, 3]
    assert path.exists()  # replay never deletes the file it reads


# -- the rig's data against the engine's FK ------------------------------------------------
def _mat(spec: rig.BoneSpec) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = np.array(spec.axes).T
    m[:3, 3] = spec.head
    return m


def _euler(angles, order):
    return model.euler_matrix(np.array([angles]), order)[0]


def _blender_pose(params, specs):
    """Blender's pose composition, written out: M = M_parent @ REST_parent^-1 @ REST @
    T(location) @ R(euler); returns armature-space heads and tails."""
    ch = rig.pose_channels(list(params), specs)
    world, heads, tails = {}, {}, {}
    for s in specs:
        basis = np.eye(4)
        basis[:3, :3] = _euler(ch[s.name]["rotation"], s.order)
        if ch[s.name]["location"] is not None:
            basis[:3, 3] = ch[s.name]["location"]
        rest = _mat(s)
        if s.parent is None:
            m = rest @ basis
        else:
            m = world[s.parent] @ np.linalg.inv(_mat(next(p for p in specs if p.name == s.parent))) @ rest @ basis
        world[s.name] = m
        heads[s.name] = m[:3, 3]
        tails[s.name] = (m @ np.array([0, s.length, 0, 1]))[:3]
    return heads, tails


@pytest.mark.parametrize("subject", [None, {"lengths": {**sk.DEFAULT_LENGTHS, "l_elbow": 0.33,
                                                        "clavicle": 0.45}}])
def test_rig_reproduces_engine_fk(subject):
    specs = rig.bone_specs(subject)
    subj = model.Subject() if subject is None else model.Subject.from_mapping(subject)
    rng = np.random.default_rng(3)
    params = rng.uniform(model.LO, model.HI, size=(200, 24))
    params[:, :3] = rng.uniform(-2, 2, size=(200, 3))
    joints = model.forward_kinematics(params, subj)
    for p, j in zip(params, joints):
        heads, tails = _blender_pose(p, specs)
        got = {"root": heads[rig.ROOT_BONE], **tails}
        for k, name in enumerate(sk.JOINTS):
            np.testing.assert_allclose(got[name], j[k], atol=1e-9)


def test_rig_rest_is_engine_tpose_and_channels_round_trip():
    specs = rig.bone_specs()
    zero = model.forward_kinematics(np.zeros(24), model.Subject())[0]
    for s in specs:
        np.testing.assert_allclose(s.tail, zero[sk.JOINTS.index(s.name)], atol=1e-12)
        assert s.order == sk.bone(s.name)["order"]
        for k, i in enumerate(s.dof):
            if i >= 0:
                assert np.isclose(np.degrees(s.lo[k]), sk.DOFS[i]["lo"])
                assert np.isclose(np.degrees(s.hi[k]), sk.DOFS[i]["hi"])
    assert sum(i >= 0 for s in specs for i in s.dof) == 21  # + 3 root translations = 24
    p = np.random.default_rng(0).uniform(model.LO, model.HI)
    back = rig.params_from_channels(rig.pose_channels(list(p), specs), specs)
    np.testing.assert_allclose(back, p, atol=1e-9)


def test_limit_constraint_exact_where_euler_decomposition_is_unique():
    specs = {s.name: s for s in rig.bone_specs()}
    exact = {n for n, s in specs.items() if rig.limit_constraint_exact(s)}
    assert exact == {"neck_top", "head", "l_shoulder", "r_shoulder", "l_wrist", "r_wrist"}
    # The rule behind it, checked numerically: of the two decompositions of a rotation,
    # the one with the smaller absolute sum is the keyed one whenever that sum < 270.
    rng = np.random.default_rng(5)
    for name, s in specs.items():
        for _ in range(300):
            a = rng.uniform(s.lo, s.hi)
            alt = np.array([a[0] + np.pi, np.pi - a[1], a[2] + np.pi])
            alt = (alt + np.pi) % (2 * np.pi) - np.pi
            if s.order == "ZXY":  # middle axis X: (x, y, z) ~ (180 - x, y + 180, z + 180)
                alt = np.array([np.pi - a[0], a[1] + np.pi, a[2] + np.pi])
                alt = (alt + np.pi) % (2 * np.pi) - np.pi
            np.testing.assert_allclose(_euler(a, s.order), _euler(alt, s.order), atol=1e-9)
            if name in exact:
                assert np.abs(a).sum() < np.abs(alt).sum()


def test_rig_rejects_bad_subjects():
    with pytest.raises(ValueError, match="l_elbow"):
        rig.bone_specs({"lengths": {"l_elbow": -0.3}})
    with pytest.raises(ValueError, match="unknown"):
        rig.bone_specs({"lengths": {"tail": 0.3}})
    with pytest.raises(ValueError, match="radii.head"):
        rig.subject_radii({"radii": {"head": "wide"}})


# -- clouds --------------------------------------------------------------------------------
def _write_npz(path, clouds, compressed=False, **extra):
    offsets = np.concatenate([[0], np.cumsum([len(c) for c in clouds])]).astype(np.int64)
    save = np.savez_compressed if compressed else np.savez
    save(path, points=np.concatenate(clouds).astype(np.float32), offsets=offsets, **extra)


@pytest.mark.parametrize("compressed", [False, True])
def test_npz_frames_read_lazily(tmp_path, compressed):
    rng = np.random.default_rng(0)
    clouds = [(rng.normal(0, 0.3, (n, 3)) + [0, 0, 1]).astype(np.float32) for n in (50, 80, 30)]
    path = tmp_path / "s.npz"
    _write_npz(path, clouds, compressed, frames=np.array([10, 11, 13]), fps=np.float64(30.0),
               viewpoints=np.array([[0.0, -2.0, 1.0]]))
    seq = cloud_io.open_sequence(path)
    assert seq.frames == [10, 11, 13] and seq.fps == 30.0
    np.testing.assert_allclose(seq.viewpoints, [[0, -2, 1]])
    assert seq.index_of(12) is None and seq.index_of(13) == 2
    for i in (2, 0, 1):
        np.testing.assert_array_equal(seq.read(i), clouds[i])


def test_folder_of_frames(tmp_path):
    rng = np.random.default_rng(1)
    for n in (3, 1, 2):
        np.savetxt(tmp_path / f"take_{n:03d}.xyz", rng.normal(0, 0.3, (20, 3)) + [0, 0, 1])
    seq = cloud_io.open_sequence(tmp_path)
    assert seq.frames == [1, 2, 3]
    assert seq.read(0).shape == (20, 3) and seq.read(0).dtype == np.float32


def test_bad_clouds_give_one_line_errors(tmp_path):
    bad = tmp_path / "bad.npz"
    np.savez(bad, points=np.zeros((4, 3), np.float32))
    with pytest.raises(cloud_io.InputError, match="offsets"):
        cloud_io.open_sequence(bad)
    obj = tmp_path / "obj.npz"
    np.savez(obj, points=np.array([None, 1], dtype=object), offsets=np.array([0, 2]))
    with pytest.raises(cloud_io.InputError) as info:
        cloud_io.open_sequence(obj)
    assert "obj.npz" in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(cloud_io.InputError, match="no such"):
        cloud_io.open_sequence(tmp_path / "missing.npz")
    torn = tmp_path / "torn.npz"
    _write_npz(torn, [np.ones((10, 3))])
    torn.write_bytes(torn.read_bytes()[:200])
    with pytest.raises(cloud_io.InputError):
        cloud_io.open_sequence(torn)


def test_frame_cache_is_bounded(tmp_path):
    clouds = [np.full((5, 3), i, np.float32) + [0, 0, 1] for i in range(40)]
    path = tmp_path / "long.npz"
    _write_npz(path, clouds)
    cache = cloud_io.FrameCache(capacity=4)
    for f in range(40):
        pts = cache.points(str(path), f)
        assert pts[0, 0] == f
        assert len(cache) <= 4
    assert cache.points(str(path), 99) is None


def test_a_strided_cloud_holds_each_frame_until_the_next(tmp_path):
    """Frame numbers 0, 3, 6, ...: scene frames 1 and 2 show frame 0's points (no flicker
    while scrubbing); a gap (a missing record) and the frames past the end show none."""
    numbers = np.r_[0, 3, 6, 12, 15]                  # 9 is missing: a gap
    clouds = [np.full((5, 3), n, np.float32) + [0, 0, 1] for n in numbers]
    path = tmp_path / "strided.npz"
    _write_npz(path, clouds, frames=numbers)
    cache = cloud_io.FrameCache(capacity=4)
    shown = [cache.points(str(path), f) for f in range(-1, 18)]
    assert [None if p is None else int(p[0, 0]) for p in shown] == [
        None, 0, 0, 0, 3, 3, 3, 6, 6, 6, None, None, None, 12, 12, 12, 15, None, None]
    assert cache.sequence(str(path)).step == 3


def test_stored_npz_member_is_sliced_not_loaded(tmp_path):
    """A stored points.npy is read from the file frame by frame, never loaded at open."""
    base = np.random.default_rng(2).normal(0, 0.3, (1000, 3)).astype(np.float32)
    clouds = [base + np.float32(0.01 * i) for i in range(50)]
    path = tmp_path / "big.npz"
    _write_npz(path, clouds)
    with zipfile.ZipFile(path) as zf:
        assert zf.getinfo("points.npy").compress_type == zipfile.ZIP_STORED
    seq = cloud_io.open_sequence(path)
    _write_npz(path, [c + np.float32(0.5) for c in clouds])  # same layout, new values
    np.testing.assert_array_equal(seq.read(37), clouds[37] + np.float32(0.5))


def test_subject_json_from_engine_round_trips(tmp_path):
    subject = model.Subject().to_json()
    p = tmp_path / "s.json"
    p.write_text(json.dumps(subject))
    specs = rig.bone_specs(json.loads(p.read_text()))
    assert [s.length for s in specs] == [sk.DEFAULT_LENGTHS[s.name] for s in specs]


@pytest.mark.skipif(sys.platform == "win32", reason="process groups are POSIX")
def test_stop_waits_for_the_group_not_only_its_leader(tmp_path):
    """A launcher (as mpiexec) that exits at once on SIGTERM while its child (a rank) takes
    a second to end: stop_process returns only when the child is gone too."""
    child = ("import signal, sys, time\n"
             "signal.signal(signal.SIGTERM, lambda *a: (time.sleep(1.0), sys.exit(0)))\n"
             "print('up', flush=True)\n"
             "time.sleep(60)\n")
    leader = textwrap.dedent(f"""
        import subprocess, sys, time
        c = subprocess.Popen([sys.executable, "-c", {child!r}], stdout=subprocess.PIPE)
        c.stdout.readline()
        print(c.pid, flush=True)
        time.sleep(60)
    """)
    proc = subprocess.Popen([sys.executable, "-c", leader], stdout=subprocess.PIPE, text=True,
                            start_new_session=True)
    rank = psutil.Process(int(proc.stdout.readline()))
    client.stop_process(proc, grace=5.0, group=True)
    assert proc.poll() is not None
    assert not rank.is_running() or rank.status() == psutil.STATUS_ZOMBIE


# -- the real engine under mpiexec: cancel reaches every rank ------------------------------
@pytest.mark.mpi
def test_cancel_under_mpiexec_leaves_no_rank_behind(tmp_path):
    mpiexec = Path(sys.executable).with_name("mpiexec")
    if not mpiexec.exists():
        pytest.skip(f"no mpiexec beside {sys.executable} (the mpich wheel installs it)")
    cloud = ROOT / "sample_scenes" / "wave" / "cloud.npz"
    if not cloud.exists():
        from tests.support import addon_scenes

        cloud = tmp_path / "seq.npz"
        addon_scenes.make_sequence(cloud, n_frames=40, n_points=600)
    out = tmp_path / "mpi.jsonl"
    cmd = commands.engine_command(sys.executable, cloud, out,
                                commands.FitOptions(particles=40, threads=1), ranks=2,
                                mpiexec=str(mpiexec))
    run = client.EngineRun(cmd, out).start()
    frames, deadline = [], time.monotonic() + 180
    while len(frames) < 3 and run.is_running and time.monotonic() < deadline:
        frames += [r for r in run.poll() if r["type"] == "frame"]
        time.sleep(0.05)
    assert len(frames) >= 3, run.stderr_text[-2000:]
    procs = psutil.Process().children(recursive=True)
    assert len(procs) >= 3  # mpiexec, its proxy, two ranks
    run.cancel()
    alive = [p for p in procs if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
    assert alive == []
    frames += [r for r in run.poll() if r["type"] == "frame"]
    assert [r["frame"] for r in frames] == sorted({r["frame"] for r in frames})


def test_without_plyfile_npz_still_reads_and_ply_says_how_to_fix(tmp_path):
    """Blender's own Python has numpy but usually not plyfile, scipy or numba: the engine's
    reader still imports and reads an npz there; a .ply names the missing package and the
    install."""
    clouds = [np.full((5, 3), 0.5, np.float32)]
    _write_npz(tmp_path / "s.npz", clouds)
    (tmp_path / "f_1.ply").write_text("ply\nformat ascii 1.0\nend_header\n")
    code = textwrap.dedent(f"""
        import sys
        class NoPly:
            def find_spec(self, name, path=None, target=None):
                top = name.split(".")[0]
                if top in ("plyfile", "scipy", "numba"):
                    raise ModuleNotFoundError(f"No module named {{top!r}}", name=top)
        sys.meta_path.insert(0, NoPly())
        from hpso_addon.core import cloud as cloud_io
        seq = cloud_io.open_sequence({str(tmp_path / "s.npz")!r})
        assert seq.read(0).shape == (5, 3)
        try:
            cloud_io.open_sequence({str(tmp_path / "f_1.ply")!r}).read(0)
        except cloud_io.InputError as exc:
            print(exc)
    """)
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout.strip()
    assert "f_1.ply" in out and "plyfile==1.1.3" in out and "\n" not in out


# -- sensor takes: --volume, the scene command, the camera ------------------------------------
def test_fit_volume_is_one_word_and_checked():
    opts = commands.FitOptions(volume=(-1.5, 1, 0, 1.5, 5, 2.25), parent_watch=True)
    cmd = commands.engine_command("/py", "depth", "o.jsonl", opts)
    assert cmd[7:] == ["--volume=-1.5,1.0,0.0,1.5,5.0,2.25", "--parent-watch"]
    for bad in [(0, 0, 0, 1, 1), (0, 0, 0, 1, 1, 0), (0, 0, float("nan"), 1, 1, 1)]:
        with pytest.raises(ValueError):
            commands.FitOptions(volume=bad).argv()


def test_scene_command():
    assert commands.scene_command("/py", "d", "s.json") == [
        "/py", "-m", "engine", "scene", "d", "--output", "s.json", "--seed", "0"]
    cmd = commands.scene_command("/py", "d", "s.json", cloud_path="w.npz", stride=3, seed=2)
    assert cmd[-6:] == ["--seed", "2", "--cloud", "w.npz", "--stride", "3"]
    with pytest.raises(ValueError):
        commands.scene_command("/py", "d", "s.json", stride=0)
    # The fit's empty room and capture box cut the imported person as the fit cuts it.
    cmd = commands.scene_command("/py", "d", "s.json", background="/empty room",
                                 volume=(-1, 1, 0, 1, 4, 2.2))
    assert cmd[-3:] == ["--background", "/empty room", "--volume=-1.0,1.0,0.0,1.0,4.0,2.2"]
    opts = commands.FitOptions(background="/empty room")
    assert commands.engine_command("/py", "d", "o", opts)[-2:] == ["--background", "/empty room"]


def test_sensor_camera_box_and_scene_file(tmp_path):
    from hpso_addon.core import sensor

    tilt = np.radians(20.0)  # a camera 1.5 m up, looking along +y, pitched down
    w = np.eye(4)
    w[:3, :3] = [[1, 0, 0], [0, -np.sin(tilt), np.cos(tilt)], [0, -np.cos(tilt), -np.sin(tilt)]]
    w[2, 3] = 1.5
    cam = sensor.camera_matrix(w)
    np.testing.assert_allclose(-cam[:3, 2], w[:3, 2])  # Blender looks down -Z, OpenCV along +z
    np.testing.assert_allclose(cam[:3, 1], -w[:3, 1])  # Blender +Y up, OpenCV y down
    assert cam[:3, :3] @ [0, 0, -1] == pytest.approx([0, np.cos(tilt), -np.sin(tilt)])
    lens = sensor.camera_lens({"width": 320, "height": 240, "fx": 280, "fy": 280,
                               "cx": 150, "cy": 130})
    assert lens["lens"] == pytest.approx(280 * 36 / 320)
    assert (lens["shift_x"], lens["shift_y"]) == pytest.approx((10 / 320, 10 / 320))
    m = np.eye(4)
    m[:3, 3], m[0, 0], m[2, 2] = (1, 2, 1), 0.5, 1.0
    assert sensor.box_bounds(m, 1.0) == pytest.approx((0.5, 1, 0, 1.5, 3, 2))
    loc, scale = sensor.default_box(w, distance=2.0)
    assert loc == pytest.approx((0, 2.0, 1.1)) and scale == (1.0, 1.0, 1.1)
    path = tmp_path / "s.json"
    path.write_text(json.dumps({"world_from_input": w.tolist(), "frames": 3}))
    assert sensor.read_scene(path)["world_from_input"].shape == (4, 4)
    path.write_text('{"world_from_input": [[1, 0], [0, 1]]}')
    with pytest.raises(sensor.InputError, match="4x4"):
        sensor.read_scene(path)


def test_scene_command_on_a_rendered_room(tmp_path):
    """The engine's scene command, run by client.run_to_end; its error is one line."""
    bvh = Path("/work/shared/mocap/bandai_namco/dataset-1_bye_normal_001.bvh")
    if not bvh.is_file():
        pytest.skip(f"{bvh} is absent: the room take is rendered from it")
    subprocess.run([sys.executable, "-m", "engine", "evaluate", "synth", str(bvh), "--room",
                    "--frames", "0:3", "--out", str(tmp_path / "t")], cwd=ROOT, check=True,
                   capture_output=True, timeout=300)
    cmd = commands.scene_command(sys.executable, tmp_path / "t" / "depth", tmp_path / "s.json",
                                 cloud_path=tmp_path / "w.npz", stride=2)
    assert client.run_to_end(cmd, timeout=120) is None
    scene = json.loads((tmp_path / "s.json").read_text())
    assert scene["scene"]["floor_found"] and scene["frames"] == 3
    seq = cloud_io.open_sequence(tmp_path / "w.npz")
    assert len(seq) == 3 and seq.viewpoints[0] == pytest.approx(scene["sensor_position"])
    assert abs(np.percentile(seq.read(0)[:, 2], 2)) < 0.03  # the floor at z = 0
    bad = commands.scene_command(sys.executable, tmp_path / "t" / "cloud.npz", tmp_path / "x.json")
    message = client.run_to_end(bad, timeout=120)
    assert message.startswith("error: ") and "--sensor-frame" in message


def test_the_panel_lists_limbs_in_body_order_by_their_labels():
    """The subject table follows the model table: trunk, neck, head, then each side's
    collar, upper arm and forearm, by label (a subject file's lengths are keyed by bone
    name, in any order)."""
    subject = json.loads(json.dumps({"lengths": dict(sorted(sk.DEFAULT_LENGTHS.items())),
                                     "radii": dict(sk.DEFAULT_RADII)}))
    rows = rig.limb_table(subject)
    assert [r[0] for r in rows] == [b["label"] for b in sk.BONES]
    assert rows[0][0] == "trunk" and rows[4][0] == "left upper arm"
    by_label = {b["label"]: b["name"] for b in sk.BONES}
    for label, length, radius in rows:
        assert length == sk.DEFAULT_LENGTHS[by_label[label]]
        assert radius == sk.DEFAULT_RADII[by_label[label]]
    # a radius the mapping lacks is 0; a name the table does not hold comes last, as written
    odd = rig.limb_table({"lengths": {"extra": 0.1, "head": 0.2}})
    assert odd == [("head", 0.2, 0.0), ("extra", 0.1, 0.0)]
