"""Benchmarks of falm_monitor: `make bench` prints every figure the issues ask for.

Each section prints lines ``name: value unit (target ...)``. Run one section with
``python bench/run.py estimator`` (several names allowed); default: all.
Timings are the best of a few repeats after a warm-up (first-touch page faults
in this VM would otherwise dominate the first pass).
"""

from __future__ import annotations

import argparse
import math
import re
import sys
import time
from collections import deque
from collections.abc import Callable

import numpy as np

SECTIONS: dict[str, Callable[[], None]] = {}


def section(fn: Callable[[], None]) -> Callable[[], None]:
    SECTIONS[fn.__name__] = fn
    return fn


MISSED: list[str] = []


def report(name: str, value: float, unit: str, target: str = "") -> None:
    """Print one figure; a target ``">= 250,000"`` or ``"<= 1.3"`` is checked, and a miss
    is marked MISSED and counted at the end."""
    tgt = ""
    if target:
        m = re.match(r"\s*(>=|<=)\s*([-+0-9.,e]+)", target)
        ok = True
        if m:
            bound = float(m.group(2).replace(",", ""))
            ok = value >= bound if m.group(1) == ">=" else value <= bound
        tgt = f"  (target {target}{'' if ok else ': MISSED'})"
        if not ok:
            MISSED.append(name)
    print(f"  {name}: {value:,.4g} {unit}{tgt}", flush=True)


def best_of(fn: Callable[[], object], repeat: int = 3) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


@section
def estimator() -> None:
    """Streaming updates/s, window-length ratio, batch samples/s."""
    from falm_monitor.config import EstimatorConfig
    from falm_monitor.estimator import TransientEstimator, estimate_batch

    print("estimator (issue 2)")
    rng = np.random.default_rng(0)
    n = 300_000
    t = (np.arange(n) * 0.01).tolist()
    dx = [tuple(r) for r in (0.3 * rng.standard_normal((n, 6))).tolist()]

    def stream(cfg: EstimatorConfig, count: int = n) -> float:
        est = TransientEstimator(cfg)
        upd = est.update
        t0 = time.perf_counter()
        for k in range(count):
            upd(t[k], dx[k])
        return (time.perf_counter() - t0) / count

    def floor_loop(window_s: float, count: int = n) -> float:
        """The floor: a minimal sliding-window slope (norm, log, deque, four running sums)."""
        win: deque = deque()
        sx = sy = sxx = sxy = 0.0
        log, hypot = math.log, math.hypot
        t0 = time.perf_counter()
        for k in range(count):
            tk = t[k]
            lv = log(hypot(*dx[k]))
            win.append((tk, lv))
            sx += tk
            sy += lv
            sxx += tk * tk
            sxy += tk * lv
            cut = tk - window_s
            while win[0][0] < cut:
                to, lo = win.popleft()
                sx -= to
                sy -= lo
                sxx -= to * to
                sxy -= to * lo
            m = len(win)
            _ = (sxy - sx * sy / m) / (sxx - sx * sx / m) if m > 1 else 0.0
        return (time.perf_counter() - t0) / count

    stream(EstimatorConfig(window_s=2.0), 20000)
    per = min(stream(EstimatorConfig(window_s=2.0)) for _ in range(3))
    report("streaming update, 6-D dx, 2 s window at 100 Hz", 1.0 / per, "updates/s",
           ">= 250,000")
    report("  time per update", per * 1e6, "us")
    # the same run, side by side: the update's rate over the floor loop's
    for w in (2.0, 10.0):
        fl = min(floor_loop(w) for _ in range(3))
        up = per if w == 2.0 else min(stream(EstimatorConfig(window_s=w)) for _ in range(3))
        report(f"  update rate / floor loop rate, {w:g} s window", fl / up, "x", ">= 0.25")
    small = min(stream(EstimatorConfig(window_s=0.1, min_samples=3)) for _ in range(3))
    large = min(stream(EstimatorConfig(window_s=100.0)) for _ in range(3))
    report("per-update time, window 10 000 samples / 10 samples", large / small, "",
           "<= 1.3")
    N = 10_000_000
    tb = np.arange(N) * 0.01
    dxb = 0.3 * rng.standard_normal((N, 6))
    cfg = EstimatorConfig(window_s=2.0)
    estimate_batch(tb[:200_000], dxb[:200_000], cfg)
    # Five runs: in this VM, faulting in the 0.7 GB of fresh result columns
    # costs 0.1 s in some runs and up to 1 s in others (huge-page compaction)
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        estimate_batch(tb, dxb, cfg)
        times.append(time.perf_counter() - t0)
    report("batch estimate_batch, 10^7 samples of 6-D dx", N / min(times), "samples/s",
           ">= 10,000,000")
    report("  median of the 5 runs", N / float(np.median(times)), "samples/s")


@section
def measure() -> None:
    """Pointwise finite-amplitude measure over 10^6 pairs of a 6-D field."""
    from falm_monitor.measure import fa_measure

    print("measure (issue 3)")
    rng = np.random.default_rng(0)
    A = rng.standard_normal((6, 6))

    def field(x: np.ndarray) -> np.ndarray:  # 6-D nonlinear field: linear + cubic + sin
        return x @ A.T - 0.1 * x**3 + np.sin(np.roll(x, 1, axis=-1))

    n = 1_000_000
    x = rng.standard_normal((n, 6))
    dx = 0.1 * rng.standard_normal((n, 6))
    for p in (2.0, 1.0, float("inf"), 3.0):
        fa_measure(field, x[:1000], dx[:1000], p)
        el = best_of(lambda p=p: fa_measure(field, x, dx, p), 3)
        report(f"fa_measure p={p:g}, 10^6 pairs of a 6-D field", n / el, "pairs/s")


@section
def pipeline() -> None:
    """Node pipeline cost per state message, from a rosbags Odometry object."""
    from rosbags.typesys import Stores, get_typestore

    from falm_monitor.config import MonitorConfig
    from falm_monitor.core.pipeline import MonitorPipeline
    from falm_monitor.io.logs.simbags import OdometryEncoder

    print("pipeline (issue 4)")
    ts = get_typestore(Stores.ROS2_JAZZY)
    enc = OdometryEncoder()
    rng = np.random.default_rng(0)
    n = 20000
    msgs = []
    for k in range(n):
        t = 1.7e9 + 0.02 * k
        p = (30.0 * k * 0.02, 0.0, 100.0)
        ref = ts.deserialize_cdr(enc.encode(t, p, (0, 0, 0, 1), (30.0, 0, 0), (0, 0, 0)),
                                 "nav_msgs/msg/Odometry")
        d = 0.2 * rng.standard_normal(3)
        st = ts.deserialize_cdr(enc.encode(t, tuple(np.add(p, d)), (0, 0, 0, 1), (30.0, 0, 0),
                                           (0, 0, 0)), "nav_msgs/msg/Odometry")
        msgs.append((t, ref, st))
    for comps in (["position", "velocity"], ["position", "velocity", "attitude"]):
        pipe = MonitorPipeline(MonitorConfig(components=comps))
        per = []
        clock = time.perf_counter_ns
        for t, ref, st in msgs:
            pipe.on_reference(ref, t)
            t0 = clock()
            pipe.on_state(st, t)
            per.append(clock() - t0)
        arr = np.array(per[1000:]) * 1e-3
        label = "+".join(comps)
        report(f"on_state ({label}) median", float(np.median(arr)), "us")
        report(f"on_state ({label}) p99", float(np.percentile(arr, 99)), "us", "<= 50 us")
    # a full 6x6 weight matrix (calibrate --whiten) against the diagonal, interleaved in
    # one run so the machine's speed is the same for both: the streaming update per state
    e, v = np.linalg.eigh(np.cov(rng.standard_normal((6, 200))) + 0.5 * np.eye(6))
    full = ((v / np.sqrt(e)) @ v.T).ravel().tolist()
    pipes = {"diagonal": MonitorPipeline(MonitorConfig(components=["position", "velocity"],
                                                       weights=[2.0, 5.0])),
             "6x6 matrix": MonitorPipeline(MonitorConfig(components=["position", "velocity"],
                                                         weights=full))}
    per = {k: [] for k in pipes}
    for t, ref, st in msgs:
        for k, pipe in pipes.items():
            pipe.on_reference(ref, t)
            t0 = clock()
            pipe.on_state(st, t)
            per[k].append(clock() - t0)
    med = {k: float(np.median(np.array(v[1000:]))) * 1e-3 for k, v in per.items()}
    for k, m in med.items():
        report(f"on_state (position+velocity, {k} weights) median", m, "us")
    report("full 6x6 matrix / diagonal", med["6x6 matrix"] / med["diagonal"], "x", "<= 1.2")
    # the state before its reference: held, then released by the reference (the
    # association's queue on the hot path); the cost of both callbacks per pair
    pipe = MonitorPipeline(MonitorConfig(components=["position", "velocity"]))
    per = []
    for t, ref, st in msgs:
        t0 = clock()
        pipe.on_state(st, t)
        pipe.on_reference(ref, t + 1e-3)
        per.append(clock() - t0)
    arr = np.array(per[1000:]) * 1e-3
    report("state held until its reference: on_state + on_reference median",
           float(np.median(arr)), "us")


def _replay_child(bag: str, out: str) -> None:
    """Run one replay in this process and print its peak RSS in KiB.

    VmHWM, not getrusage: ru_maxrss survives fork and exec on Linux, so a child
    would report the benchmark's own peak while it built the bags.
    """
    from pathlib import Path

    from falm_monitor.config import MonitorConfig
    from falm_monitor.replay import replay_bag

    cfg = MonitorConfig(state_topic="/bench/state", reference_topic="/bench/reference")
    replay_bag(Path(bag), cfg, Path(out))
    status = Path("/proc/self/status").read_text()
    print(next(int(ln.split()[1]) for ln in status.splitlines() if ln.startswith("VmHWM:")))


def _bench_bag(path, n_msgs: int, storage: str):
    from falm_monitor.io.logs.simbags import OdometrySeries, write_odometry_bag

    n = n_msgs // 2
    rng = np.random.default_rng(1)
    t = 1.7e9 + 0.01 * np.arange(n)
    pos = np.stack([30.0 * (t - t[0]), np.zeros(n), 100.0 - 0.5 * (t - t[0])], axis=1)
    vel = np.tile([30.0, 0.0, -0.5], (n, 1))
    ref = OdometrySeries(t, pos, vel)
    st = OdometrySeries(t, pos + 0.2 * rng.standard_normal((n, 3)),
                        vel + 0.1 * rng.standard_normal((n, 3)))
    return write_odometry_bag(path, {"/bench/reference": ref, "/bench/state": st},
                              storage=storage, receive_delay_s=0.001)


@section
def replay() -> None:
    """Replay messages/s next to rosbags' raw iteration, and peak memory vs bag length."""
    import subprocess
    import tempfile
    from pathlib import Path

    from rosbags.highlevel import AnyReader

    from falm_monitor.config import MonitorConfig
    from falm_monitor.replay import replay_bag

    print("replay (issue 5)")
    tmp = Path(tempfile.mkdtemp(prefix="falm-bench-"))
    cfg = MonitorConfig(state_topic="/bench/state", reference_topic="/bench/reference")
    for storage in ("sqlite3", "mcap"):
        bag = _bench_bag(tmp / f"b1_{storage}", 1_000_000, storage)

        def raw(bag=bag) -> int:
            with AnyReader([bag]) as r:
                k = 0
                for _ in r.messages(connections=r.connections):
                    k += 1
                return k

        raw()
        t_raw = best_of(raw, 2)
        t_rep = best_of(lambda bag=bag: replay_bag(bag, cfg, tmp / "out"), 2)
        report(f"{storage}: rosbags raw iteration", 1e6 / t_raw, "msg/s")
        report(f"{storage}: falm replay (CSV + summary)", 1e6 / t_rep, "msg/s")
        report(f"{storage}: replay / raw ratio", t_raw / t_rep, "", ">= 0.5")
    rss = {}
    for n in (1_000_000, 4_000_000):
        bag = _bench_bag(tmp / f"mem_{n}", n, "mcap")
        out = subprocess.run([sys.executable, __file__, "--child", str(bag), str(tmp / "mo")],
                             capture_output=True, text=True, check=True).stdout
        rss[n] = int(out.strip().splitlines()[-1]) / 1024.0
        report(f"peak RSS replaying {n:,} messages", rss[n], "MiB")
    report("peak memory, 4x the messages / 1x", rss[4_000_000] / rss[1_000_000], "",
           "<= 1.5")
    import shutil

    shutil.rmtree(tmp, ignore_errors=True)


def _wall(cmd: list[str], repeat: int = 3) -> float:
    """Best wall time of a command run as a user runs it (a new process each time)."""
    import os
    import subprocess

    env = {**os.environ, "MPLBACKEND": "Agg"}
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True, env=env)
        times.append(time.perf_counter() - t0)
    return min(times)


@section
def evo() -> None:
    """falm replay against evo_ape on the same bag and topic pair (ROS 1, ROS 2), wall time."""
    import shutil
    import tempfile
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    import mavbag

    print("replay against evo_ape (same bag, same topics, SE(3) alignment; best of 3 runs)")
    evo_ape = shutil.which("evo_ape")
    falm = shutil.which("falm")
    if evo_ape is None or falm is None:
        print("  evo_ape not installed (pip install evo, the bench extra): skipped")
        MISSED.append("evo: not installed")
        return
    tmp = Path(tempfile.mkdtemp(prefix="falm-bench-evo-"))
    cases = [("ROS 1", "ros1", "receive", "bag"),
             ("ROS 1 merged offline", "ros1", "merged", "bag"),
             ("ROS 2 mcap", "mcap", "receive", "bag2"),
             ("ROS 2 sqlite3", "sqlite3", "receive", "bag2")]
    for name, kind, order, evo_kind in cases:
        log = mavbag.write(tmp / f"{kind}-{order}{'.bag' if kind == 'ros1' else ''}", kind,
                           order=order)
        n = 6600 * 2
        t_evo = _wall([evo_ape, evo_kind, str(log), mavbag.GT, mavbag.EST, "-a"])
        t_falm = _wall([falm, "replay", str(log), "--state-topic", mavbag.EST,
                        "--reference-topic", mavbag.GT, "--components", "position,attitude",
                        "--align", "se3", "--out", str(tmp / "out"), "--overwrite", "--quiet"])
        t_list = _wall([falm, "replay", str(log), "--list"])
        report(f"{name}: evo_ape bag{'2' if evo_kind == 'bag2' else ''} -a", t_evo, "s")
        report(f"{name}: falm replay --align se3 ({n:,} messages of 26,400)", t_falm, "s")
        report(f"{name}: falm replay --list", t_list, "s")
        report(f"{name}: falm / evo_ape wall time", t_falm / t_evo, "", "<= 1.0")
    shutil.rmtree(tmp, ignore_errors=True)


@section
def mc() -> None:
    """1000-realisation exact-protocol study vs a solve_ivp loop: time and accuracy."""
    from falm_monitor.validation import (
        evaluate,
        initial_conditions,
        integrate_fixed,
        integrate_loop,
    )

    print("validate-mc (issue 6)")
    n = 1000
    x0 = initial_conditions(n, 0)
    dx0 = np.tile([1e-2, 0.0], (n, 1))
    integrate_fixed(x0[:10], dx0[:10], 20.0, 0.01, 1, 10.0)
    t_fix = best_of(lambda: integrate_fixed(x0, dx0, 20.0, 0.01, 1, 10.0), 2)
    tr = integrate_fixed(x0, dx0, 20.0, 0.01, 1, 10.0)
    t_eval = best_of(lambda: evaluate(tr, "exact"), 2)
    t0 = time.perf_counter()
    integrate_loop(x0, dx0, 20.0, 0.01, 10.0)
    t_loop = time.perf_counter() - t0
    report("exact protocol, 1000 realisations, vectorised fixed-step RK8", t_fix, "s")
    report("plain loop of solve_ivp DOP853 (rtol 1e-10, atol 1e-12), same grid, event",
           t_loop, "s")
    report("speed-up of the integration", t_loop / t_fix, "x", ">= 20")
    report("metrics of the 1000 realisations (the same for both)", t_eval, "s")
    report("speed-up of the whole study (integration + metrics)",
           (t_loop + t_eval) / (t_fix + t_eval), "x")
    sub = np.arange(40)  # includes escaping realisations
    ref = integrate_loop(x0[sub], dx0[sub], 20.0, 0.01, 10.0, rtol=1e-13, atol=1e-30)
    fix = integrate_fixed(x0[sub], dx0[sub], 20.0, 0.01, 1, 10.0)
    lp = integrate_loop(x0[sub], dx0[sub], 20.0, 0.01, 10.0)

    def max_err(tr) -> float:
        worst = 0.0
        for j in range(len(sub)):
            # grid points both have, clear of the last 0.5 s before an escape
            end = min(ref.escape_t[j], tr.escape_t[j]) - 0.5
            m = ref.valid[j] & tr.valid[j] & (ref.t < end)
            a = np.log(np.linalg.norm(tr.dx[j][m], axis=1))
            b = np.log(np.linalg.norm(ref.dx[j][m], axis=1))
            worst = max(worst, float(np.max(np.abs(a - b))) if m.any() else 0.0)
        return worst

    report(f"max |ln||dx|| error| vs rtol 1e-13 reference ({len(sub)} realisations, "
           f"{int(np.isfinite(ref.escape_t).sum())} escaping): fixed-step", max_err(fix), "")
    report("  same for the solve_ivp loop", max_err(lp), "", "fixed-step <= loop")


@section
def campaign() -> None:
    """The default detection campaign (300 descents, all cores), end to end."""
    import os
    import subprocess
    import tempfile

    print("campaign (issue 14)")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "falm_monitor", "campaign", "--out",
                        f"{tmp}/c", "--quiet"], check=True, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
    report(f"default campaign (300 runs, {os.cpu_count()} jobs), wall", wall, "s", "<= 300")


@section
def fleet() -> None:
    """200 small bags: fleet --jobs 1, --jobs 2, a 2-worker Dask LocalCluster."""
    import os
    import tempfile
    from pathlib import Path

    from distributed import Client, LocalCluster

    from falm_monitor.config import MonitorConfig
    from falm_monitor.fleet.cli import run_fleet
    from falm_monitor.fleet.sources import discover
    from falm_monitor.io.logs.simbags import OdometrySeries, write_odometry_bag

    print("fleet (issue 16)")
    cfg = MonitorConfig(state_topic="/s", reference_topic="/r", components=["position"])
    explicit = frozenset({"state_topic", "reference_topic", "components"})
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "logs"
        n = 2000
        for i in range(200):
            rng = np.random.default_rng(i)
            t = 1.7e9 + np.arange(n) / 50.0
            pos = np.stack([10 * (t - t[0]), np.zeros(n), np.full(n, 5.0)], axis=1)
            vel = np.tile([10.0, 0.0, 0.0], (n, 1))
            write_odometry_bag(root / f"b{i:03d}", {
                "/s": OdometrySeries(t, pos + 0.05 * rng.standard_normal((n, 3)), vel),
                "/r": OdometrySeries(t, pos, vel)})
        logs = discover([root])
        # warm-up: imports (matplotlib for the fleet page) are not what is measured
        run_fleet(logs[:2], cfg, explicit, Path(tmp) / "warm", jobs=2)
        t0 = time.perf_counter()
        seq, _ = run_fleet([root], cfg, explicit, Path(tmp) / "seq", jobs=1)
        t_seq = time.perf_counter() - t0
        t0 = time.perf_counter()
        pool, _ = run_fleet([root], cfg, explicit, Path(tmp) / "pool", jobs=2)
        t_pool = time.perf_counter() - t0
        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                          dashboard_address=None) as cluster, Client(cluster) as client:
            client.run(lambda: None)  # the workers are up before the clock starts
            t0 = time.perf_counter()
            dask, _ = run_fleet([root], cfg, explicit, Path(tmp) / "dask", dask=client)
            t_dask = time.perf_counter() - t0
        small, _ = run_fleet([root / f"b{i:03d}" for i in range(50)], cfg, explicit,
                             Path(tmp) / "small", jobs=2)
    m = len(logs)
    report(f"{m} bags of {2 * n} messages, fleet --jobs 1 (one after another)", t_seq, "s")
    report("fleet --jobs 2 (local pool, startup and the fleet page included)", t_pool, "s")
    report("speed-up of --jobs 2 over --jobs 1", t_seq / t_pool, "x", ">= 1.7")
    report("fleet on a 2-worker Dask LocalCluster", t_dask, "s")
    report("Dask overhead per task (against half the sequential time)",
           1000 * (t_dask - t_seq / 2) / m, "ms")
    rss = [o.summary.worker_peak_rss_kb / 1024 for o in pool]
    rss_small = [o.summary.worker_peak_rss_kb / 1024 for o in small]
    report("peak memory per pool worker, 50 logs", max(rss_small), "MiB")
    report("  same, 200 logs (flat: no growth with the number of logs)", max(rss), "MiB",
           f"<= {1.1 * max(rss_small):.1f}")
    report("cores here", float(os.cpu_count() or 1), "")


def _proc_cpu(pid: int) -> float:
    """User + system CPU seconds of a process (Linux /proc)."""
    from pathlib import Path

    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    import os

    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _drive(cmd: list[str], rate: float, dur: float) -> dict:
    """Start ``cmd`` (a node), feed it state + reference at ``rate`` for ``dur`` s.

    Returns its CPU share of one core, the state-publish -> falm/indicators
    latencies (ms) and the number of states sent and answered. With ``rate`` 0 it
    measures the idle CPU over ``dur`` s.
    """
    import os
    import subprocess

    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Float64MultiArray

    env = dict(os.environ, PYTHONUNBUFFERED="1")
    node = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    io = rclpy.create_node("falm_bench_io", context=ctx)
    st = io.create_publisher(Odometry, "state", 10)
    rf = io.create_publisher(Odometry, "reference", 10)
    sent: dict[float, int] = {}
    lat: list[float] = []

    def on_ind(m) -> None:
        t0 = sent.pop(m.data[0], None)
        if t0 is not None:
            lat.append((time.perf_counter_ns() - t0) * 1e-6)

    io.create_subscription(Float64MultiArray, "falm/indicators", on_ind, 1000)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(io)
    try:
        end = time.monotonic() + 20
        while time.monotonic() < end and (st.get_subscription_count() == 0
                                          or rf.get_subscription_count() == 0):
            ex.spin_once(timeout_sec=0.05)
        time.sleep(1.0)  # the node's start-up is not what is measured
        cpu0, wall0 = _proc_cpu(node.pid), time.monotonic()
        n = int(rate * dur)
        if not n:
            time.sleep(dur)
        period = 1.0 / rate if rate else 0.0
        next_t = time.perf_counter()
        for k in range(n):
            t = 1000.0 + k * period
            m = Odometry()
            m.header.stamp.sec = int(t)
            m.header.stamp.nanosec = int(round((t - int(t)) * 1e9))
            m.pose.pose.orientation.w = 1.0
            rf.publish(m)
            m.pose.pose.position.x = 1.0 + 0.001 * k
            sent[m.header.stamp.sec + m.header.stamp.nanosec * 1e-9] = time.perf_counter_ns()
            st.publish(m)
            next_t += period
            while True:  # keep the rate, taking what comes back without a busy loop
                left = next_t - time.perf_counter()
                if left <= 0:
                    break
                ex.spin_once(timeout_sec=left)
        cpu1, wall1 = _proc_cpu(node.pid), time.monotonic()
        drain = time.monotonic() + 2.0
        while time.monotonic() < drain:
            ex.spin_once(timeout_sec=0.05)
    finally:
        node.send_signal(2)
        try:
            node.wait(timeout=10)
        except subprocess.TimeoutExpired:
            node.kill()
        ex.shutdown()
        io.destroy_node()
        rclpy.try_shutdown(context=ctx)
    return {"cpu": 100 * (cpu1 - cpu0) / (wall1 - wall0), "lat": np.array(lat), "n": n,
            "answered": len(lat)}


@section
def live() -> None:
    """The node against a floor node (same inputs, one array out, nothing computed)."""
    print("live node against the floor node (issue 24)")
    try:
        import rclpy  # noqa: F401
        from nav_msgs.msg import Odometry  # noqa: F401
    except ImportError:
        print("  skipped: rclpy is not importable (make bench installs it from PyPI)")
        return
    from pathlib import Path

    floor = [sys.executable, str(Path(__file__).with_name("floor_node.py"))]
    node = [sys.executable, "-m", "falm_monitor.ros.node", "--ros-args", "-p",
            "components:=[position]", "-p", "window_s:=0.5", "-p", "stale_timeout_s:=5.0"]
    kinds = [k for k in ("events", "single_threaded") if _has_executor(k)]
    for kind in kinds:
        for rate in (100.0, 1000.0):
            f = _drive([*floor, kind], rate, 6.0)
            m = _drive([*node, "-p", f"executor:={kind}"], rate, 6.0)
            tag = f"{kind}, {rate:g} Hz"
            for who, r in (("floor", f), ("node", m)):
                a = r["lat"] if len(r["lat"]) else np.array([np.nan])
                report(f"{tag}: {who} CPU (of one core)", r["cpu"], "%")
                report(f"{tag}: {who} latency p50", float(np.median(a)), "ms")
                report(f"{tag}: {who} latency p99", float(np.percentile(a, 99)), "ms")
            report(f"{tag}: node CPU / floor CPU", m["cpu"] / max(f["cpu"], 1e-9), "x",
                   "<= 1.5")
            fa = f["lat"] if len(f["lat"]) else np.array([np.inf])
            ma = m["lat"] if len(m["lat"]) else np.array([np.inf])
            report(f"{tag}: node p99 - floor p99", float(np.percentile(ma, 99)
                                                         - np.percentile(fa, 99)), "ms",
                   "<= 1.0")
            report(f"{tag}: states the node did not answer (of {m['n']})",
                   float(m["n"] - m["answered"]), "", "<= 0")
        idle = _drive([*node, "-p", f"executor:={kind}"], 0.0, 10.0)
        report(f"{kind}: node idle 10 s, no inputs (of one core)", idle["cpu"], "%", "<= 1.0")


def _has_executor(kind: str) -> bool:
    if kind != "events":
        return True
    import rclpy.experimental

    return hasattr(rclpy.experimental, "EventsExecutor")


def _baseline_tree(rev: str):
    """Check out ``rev`` into a worktree under bench/out (kept for the next run)."""
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    sha = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", rev], check=True,
                         capture_output=True, text=True).stdout.strip()
    tree = root / "bench" / "out" / f"baseline-{sha}"
    if not tree.is_dir():
        subprocess.run(["git", "-C", str(root), "worktree", "add", "--detach", "-f",
                        str(tree), sha], check=True, capture_output=True)
    return tree


def _run_baseline(tree, rev: str, name: str) -> None:
    """Run one section of the baseline's own bench on its own package (not counted)."""
    import os
    import subprocess

    env = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run([sys.executable, str(tree / "bench" / "run.py"), name], cwd=tree,
                         env=env, capture_output=True, text=True)
    for line in out.stdout.splitlines():
        if line.startswith("  "):
            shown = line.strip().replace(": MISSED", ": missed, not counted")
            print(f"  [baseline {rev}] {shown}", flush=True)


def main(argv: list[str] | None = None) -> int:
    if argv is None and len(sys.argv) > 1 and sys.argv[1] == "--child":
        _replay_child(sys.argv[2], sys.argv[3])
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("sections", nargs="*", choices=[*SECTIONS, []], help="sections to run")
    ap.add_argument("--baseline", metavar="REV",
                    help="also run each section on git revision REV (a worktree), right "
                         "after this version's, so the two are measured in the same run")
    args = ap.parse_args(argv)
    names = args.sections or list(SECTIONS)
    base = _baseline_tree(args.baseline) if args.baseline else None
    for name in names:
        SECTIONS[name]()
        if base is not None:
            _run_baseline(base, args.baseline, name)
    if MISSED:
        print(f"{len(MISSED)} target(s) MISSED: {'; '.join(MISSED)}")
        return 1
    print("every target met")
    return 0


if __name__ == "__main__":
    sys.exit(main())
