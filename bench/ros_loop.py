"""Fleet scale of the ROS loop: lockstep steps/s, realtime missed actions, CPU, memory, latency.

    python bench/ros_loop.py [--sizes 3 8 16 32 64] [--hosts 1 2 4] [--steps 100]
        [--runtimes torchscript onnx]
    python bench/ros_loop.py --sizes 32 --hosts 2 --soak 600       # the 10-minute soak
    python bench/ros_loop.py --sizes 32 64 --hosts 2 --dashboard   # with the dashboard open

For each fleet size (layouts: small 3, medium 8, large 32, xlarge 128; 16 and 64 robots are
grid layouts written to a temp file, ``GridLayoutSpec`` like the presets) and each number of
agent processes (hosts of ``ceil(N / hosts)`` robots; for 3 and 8 robots also one process per
robot) it runs
``scalecomm launch warehouse`` without recording, twice:

* lockstep: steps/s while stepping (the launcher's per-second KPI series, start-up excluded);
* realtime at 10 Hz (real-time factor 10; one decision step = 1 simulated second): actions that
  missed their step, as a share of N x steps.

Per run: CPU per robot-step (the sim's CPU since step 0 plus each agent process's CPU since its
robots went live, from their status reports, / (N x steps)); memory per robot (RSS of the agent
processes near the end / N); decision latency from observation receipt to action publish inside
the agents (median of the robots' medians, worst robot's p99) and the end-to-end round trip from
the sim's observation publish to its receipt of the action (median, p99 over the sim's 10-second
status windows); the sim's own costs per step (world, publishing); the agents' batched forward
pass alone (``act_batch``: median of the processes' medians, worst p99) and, per process, its RSS
(the largest: a standalone agent's whole footprint when it hosts one robot). Every run is made
once per runtime (``--runtimes``, :mod:`policies.inference`), one after the other in the same
benchmark run, and the ONNX rows' forward p99 over TorchScript's is printed for each run. The
policy is an untrained TorchScript export per layout (inference cost does not depend on
training). The load average is printed with every row.

``--dashboard``: every run also starts the dashboard (``launch --dashboard``) and keeps its page
open in a headless Chromium (bench/dashboard_view.py), so the sim sends its visualisation
topics to a reader and the machine carries the dashboard and the browser too. With ``--soak``
it also samples, every 10 s, the dashboard's RSS, the page's JavaScript heap and the browser's
RSS (``<soak-out>_page.json`` and ``.png``).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


PRESET_FOR = {3: "small", 8: "medium", 32: "large", 128: "xlarge"}
UNSIGNED = False  # --unsigned: the runs without a fleet key (what signing costs)
DASHBOARD = False  # --dashboard: a dashboard and its page open in a browser beside every run
GRID_FOR = {16: (6, 4), 64: (12, 6)}  # robots -> (block columns, block rows)


def layout_for(robots: int, folder: Path) -> str:
    """A preset name, or a grid layout YAML written to ``folder``."""
    if robots in PRESET_FOR:
        return PRESET_FOR[robots]
    from sim_world.layout import GridLayoutSpec, grid_layout

    cols, rows = GRID_FOR[robots]
    path = folder / f"grid{robots}.yaml"
    grid_layout(f"grid{robots}", GridLayoutSpec(cols, rows, robots)).to_yaml(path)
    return str(path)


def child_pids(pid: int) -> list[int]:
    """The processes ``pid`` started (none once it is gone)."""
    try:
        return [child.pid for child in psutil.Process(pid).children()]
    except psutil.NoSuchProcess:
        return []


def _rss_mb(pid: int) -> float:
    """Resident memory of a process [MB] (0 once it is gone)."""
    try:
        return psutil.Process(pid).memory_info().rss / 2**20
    except psutil.NoSuchProcess:
        return 0.0


def cpu_s(pid: int) -> float:
    """User + system CPU of a process so far [s] (0 once it is gone)."""
    try:
        times = psutil.Process(pid).cpu_times()
    except psutil.NoSuchProcess:
        return 0.0
    return times.user + times.system


def _command_has(pid: int, *words: str) -> bool:
    """Whether the process's command line has one of ``words`` as an argument (False once it
    is gone)."""
    try:
        return any(word in psutil.Process(pid).cmdline() for word in words)
    except psutil.NoSuchProcess:
        return False


def _is_agent(pid: int) -> bool:
    return _command_has(pid, "agent", "agents")


def whole_fleet(agent_rss: list[float], processes: int) -> list[float] | None:
    """The agent processes' RSS sample if it covers all ``processes`` of them, else None: while
    the fleet starts or ends, a host missing (or one that just exited, read as 0 MB) would
    read as memory freed."""
    if len(agent_rss) != processes or min(agent_rss, default=0.0) <= 0.0:
        return None
    return agent_rss


def _policy(layout: str, folder: Path) -> Path:
    from policies.runtime import export_untrained_policy
    from sim_world.config import WarehouseConfig
    from sim_world.obs_layout import observation_layout_of

    path = folder / f"untrained_{Path(layout).stem}.pt"
    if not path.exists():
        export_untrained_policy(path, observation_layout_of(WarehouseConfig(layout=layout)))
    return path


def _launch(
    robots, per_process, mode, steps, folder, executor, runtime="auto", real_time_factor=10.0
):
    unsigned = ["--unsigned"] if UNSIGNED else []
    layout = layout_for(robots, folder)
    out = folder / f"{mode}_{robots}_{per_process}_{executor}_{runtime}.json"
    cmd = [sys.executable, "-m", "scalecomm_ros.cli", "launch", "warehouse"]
    cmd += ["--agents", str(robots), "--layout", layout, "--mode", mode, "--steps", str(steps)]
    cmd += ["--policy", str(_policy(layout, folder)), "--agents-per-process", str(per_process)]
    cmd += ["--executor", executor, "--no-progress", "--json", str(out), "--overwrite", *unsigned]
    cmd += ["--runtime", runtime]
    if DASHBOARD:
        cmd += ["--dashboard", "--dashboard-port", str(free_port())]
    if mode == "realtime":
        cmd += ["--real-time-factor", str(real_time_factor)]
    return cmd, out


def free_port() -> int:
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _is_dashboard(pid: int) -> bool:
    return _command_has(pid, "dashboard")


def run_once(
    robots,
    per_process,
    mode,
    steps,
    folder,
    executor="events",
    soak_rss=None,
    soak_page=None,
    runtime="auto",
) -> dict:
    cmd, out = _launch(robots, per_process, mode, steps, folder, executor, runtime)
    load = os.getloadavg()[0]
    proc = subprocess.Popen(
        cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    page = None
    if DASHBOARD:
        from bench.dashboard_view import PageWatcher

        page = PageWatcher(f"http://127.0.0.1:{cmd[cmd.index('--dashboard-port') + 1]}/")
    rss: list[float] = []
    processes = math.ceil(robots / per_process)
    started = time.monotonic()
    sampled = -math.inf
    dashboard_cpu = 0.0
    while proc.poll() is None:
        page.wait(1.0) if page else time.sleep(1.0)
        agent_rss = whole_fleet([_rss_mb(k) for k in child_pids(proc.pid) if _is_agent(k)],
                                processes)  # fmt: skip
        if page is not None:  # its last reading before it exits with the run
            dashboard_cpu = max([dashboard_cpu] + [cpu_s(k) for k in child_pids(proc.pid)
                                                   if _is_dashboard(k)])  # fmt: skip
        if agent_rss is None:
            continue
        rss = agent_rss
        now = time.monotonic() - started
        if soak_rss is not None:
            soak_rss.append((now, sum(agent_rss)))
        if page is not None and soak_page is not None and now - sampled >= 10.0:
            sampled = now
            server = sum(_rss_mb(k) for k in child_pids(proc.pid) if _is_dashboard(k))
            soak_page.append({"t": now, "dashboard_rss_mb": server, **page.sample()})
    report = json.loads(out.read_text()) if out.exists() else {}
    row = summarise(report, robots, per_process, mode, steps, rss)
    row.update(executor=executor, exit=proc.returncode, load_before=load, dashboard=DASHBOARD)
    row.update(runtime=runtime, rss_mb_per_process_max=max(rss) if rss else None)
    if page is not None:
        from bench.dashboard_view import processes_with

        row["page_frames"] = page.sample()["frames"]
        row["page_errors"] = page.errors
        # CPU per second of the run: what the dashboard and the browser take from the fleet.
        wall = time.monotonic() - started
        row["dashboard_cpu_pct"] = 100.0 * dashboard_cpu / wall
        row["browser_cpu_pct"] = 100.0 * sum(map(cpu_s, processes_with(page.profile))) / wall
        page.close()
    if proc.returncode:
        row["stderr"] = proc.stderr.read()[-2000:]
    return row


def _stepping_rate(series: list) -> float | None:
    """Steps/s from the (wall, steps done, missed) series, the first step excluded."""
    points = [(t, done) for t, done, _ in series if done >= 1]
    if len(points) < 2 or points[-1][0] <= points[0][0]:
        return None
    return (points[-1][1] - points[0][1]) / (points[-1][0] - points[0][0])


def _episode_rate(sim: list, steps: int) -> float | None:
    """Steps/s from the sim's own clock: step 0 published -> the last step (start-up excluded)."""
    walls = [s["episode_wall_s"] for s in sim if s.get("episode_wall_s")]
    return steps / walls[-1] if walls else None


def _agent_cpu(statuses: dict) -> float:
    """Each agent process's CPU since its robots went live (the status with most decisions)."""
    per_process: dict[str, dict] = {}
    for s in statuses.values():
        cur = per_process.get(s.get("instance"))
        if cur is None or s.get("decisions", 0) > cur.get("decisions", 0):
            per_process[s.get("instance")] = s
    return sum(s.get("cpu_s_since_live", 0.0) for s in per_process.values())


def summarise(report: dict, robots, per_process, mode, steps, rss) -> dict:
    sim = [s for s in report.get("sim_status", []) if s.get("window_steps")]
    agents = report.get("agent_status", {})
    medians = sorted(a["latency_ms_median"] for a in agents.values() if a.get("latency_ms_median"))
    p99 = [a["latency_ms_p99"] for a in agents.values() if a.get("latency_ms_p99") is not None]
    forward = sorted(a["forward_ms_median"] for a in agents.values() if a.get("forward_ms_median"))
    forward99 = [a["forward_ms_p99"] for a in agents.values() if a.get("forward_ms_p99")]
    ran_on = sorted({a.get("runtime", "") for a in agents.values()})
    trips = [s["round_trip_ms_median"] for s in sim if s.get("round_trip_ms_median")]
    trip99 = [s["round_trip_ms_p99"] for s in sim if s.get("round_trip_ms_p99")]
    sim_cpu = max((s.get("cpu_s_since_start", 0.0) for s in sim), default=0.0)
    robot_steps = robots * steps
    weights = [s["window_steps"] for s in sim]

    def per_step(key):
        return sum(s[key] * w for s, w in zip(sim, weights, strict=True)) / max(sum(weights), 1)

    return {
        "robots": robots,
        "processes": math.ceil(robots / per_process),
        "mode": mode,
        "steps": steps,
        "steps_per_s": _episode_rate(sim, steps) or _stepping_rate(report.get("series", [])),
        "missed_actions": report.get("missed_actions"),
        "missed_pct": 100.0 * report["missed_actions"] / robot_steps
        if report.get("missed_actions") is not None
        else None,
        "cpu_ms_per_robot_step": 1e3 * (sim_cpu + _agent_cpu(agents)) / robot_steps,
        "sim_world_ms_per_step": per_step("world_ms_per_step") if sim else None,
        "sim_publish_ms_per_step": per_step("publish_ms_per_step") if sim else None,
        "rss_mb_per_robot": sum(rss) / robots if rss else None,
        "latency_ms_median": medians[len(medians) // 2] if medians else None,
        "latency_ms_p99_worst": max(p99) if p99 else None,
        "round_trip_ms_median": sorted(trips)[len(trips) // 2] if trips else None,
        "round_trip_ms_p99": max(trip99) if trip99 else None,
        "forward_ms_median": forward[len(forward) // 2] if forward else None,
        "forward_ms_p99_worst": max(forward99) if forward99 else None,
        "ran_on": ",".join(ran_on),
        "torch_imported": any(a.get("torch_imported") for a in agents.values()),
    }


def _fmt(value, spec=".1f") -> str:
    return "-" if value is None else format(value, spec)


def print_table(rows: list[dict]) -> None:
    print(
        "\n| robots | processes | mode | runtime (torch imported) | steps/s | missed | "
        "CPU per robot-step [ms] | sim world / publish per step [ms] | RSS per robot / largest "
        "process [MB] | forward median / p99 [ms] | decision latency median / p99 [ms] | "
        "round trip median / p99 [ms] | load before |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        missed = f"{r['missed_actions']} ({_fmt(r['missed_pct'], '.2f')} %)"
        mode = r["mode"] + (" + dashboard" if r.get("dashboard") else "")
        torch_in = "torch" if r.get("torch_imported") else "no torch"
        print(
            f"| {r['robots']} | {r['processes']} | {mode} | {r.get('ran_on')} ({torch_in}) | "
            f"{_fmt(r['steps_per_s'])} | {missed} | {_fmt(r['cpu_ms_per_robot_step'], '.2f')} | "
            f"{_fmt(r['sim_world_ms_per_step'])} / {_fmt(r['sim_publish_ms_per_step'])} | "
            f"{_fmt(r['rss_mb_per_robot'], '.0f')} / {_fmt(r.get('rss_mb_per_process_max'), '.0f')}"
            f" | {_fmt(r.get('forward_ms_median'), '.2f')} / "
            f"{_fmt(r.get('forward_ms_p99_worst'), '.2f')} | "
            f"{_fmt(r['latency_ms_median'], '.2f')} / {_fmt(r['latency_ms_p99_worst'], '.2f')} | "
            f"{_fmt(r['round_trip_ms_median'], '.1f')} / {_fmt(r['round_trip_ms_p99'], '.1f')} | "
            f"{r['load_before']:.2f} |"
        )
    print_forward_ratios(rows)
    viewed = [r for r in rows if r.get("dashboard")]
    if viewed:
        print("\n| robots | mode | dashboard CPU [% core] | browser CPU [% core] | frames drawn |")
        print("|---|---|---|---|---|")
        for r in viewed:
            print(
                f"| {r['robots']} | {r['mode']} | {_fmt(r.get('dashboard_cpu_pct'))} | "
                f"{_fmt(r.get('browser_cpu_pct'))} | {r.get('page_frames')} |"
            )


def print_forward_ratios(rows: list[dict]) -> None:
    """Each ONNX run's forward p99 (and median) over the TorchScript run of the same fleet."""
    key = ("robots", "processes", "mode")
    script = {tuple(r[k] for k in key): r for r in rows if r.get("ran_on") == "torchscript"}
    lines = []
    for r in rows:
        ref = script.get(tuple(r[k] for k in key))
        if (
            r.get("ran_on") not in ("onnx", "numpy")
            or ref is None
            or not ref.get("forward_ms_p99_worst")
        ):
            continue
        p99 = (r.get("forward_ms_p99_worst") or 0.0) / ref["forward_ms_p99_worst"]
        median = (r.get("forward_ms_median") or 0.0) / (ref.get("forward_ms_median") or 1.0)
        lines.append(
            f"| {r['robots']} | {r['processes']} | {r['mode']} | {r['ran_on']} | {median:.2f} | "
            f"{p99:.2f} |"
        )
    if lines:
        print("\n| robots | processes | mode | runtime | forward median / torchscript's | p99 |")
        print("|---|---|---|---|---|---|")
        print("\n".join(lines))


def soak(args, folder: Path) -> int:
    robots = args.sizes[0]
    per = math.ceil(robots / args.hosts[0])
    steps = int(args.soak * 10)
    rss: list[tuple[float, float]] = []
    page: list[dict] = []
    row = run_once(
        robots, per, "realtime", steps, folder, args.executor, rss, page, args.runtimes[0]
    )
    print(json.dumps(row), flush=True)
    print_table([row])
    report = json.loads(next(folder.glob("realtime_*.json")).read_text())
    series = report.get("series", [])
    late = [m for t, _, m in series if t >= 30.0]
    after = (late[-1] - late[0]) if late else None
    warm = [r for t, r in rss if t >= 60.0]
    growth = 100.0 * (warm[-1] / warm[0] - 1.0) if len(warm) > 1 else None
    windows = [s for s in report.get("sim_status", []) if s.get("round_trip_ms_p99")]
    # The episode's last window is a second or two long; its p99 is of a handful of samples.
    full = [w for w in windows if w.get("window_s", 0.0) >= 5.0]
    if args.soak_out:
        write_soak(Path(args.soak_out), row, rss, series, windows)
        if page:
            write_page_soak(Path(args.soak_out + "_page"), row, page)
    print(
        f"\nsoak: {robots} robots, {args.hosts[0]} hosts, {args.soak:g} s realtime at 10 Hz: "
        f"agent RSS {warm[0] if warm else 0:.0f} MB at 60 s -> {warm[-1] if warm else 0:.0f} MB "
        f"at the end ({_fmt(growth, '+.1f')} %); missed actions after the first 30 s: {after}; "
        "round trip p99 per 10 s window, first / last: "
        f"{_fmt(full[1]['round_trip_ms_p99'] if len(full) > 1 else None)} / "
        f"{_fmt(full[-1]['round_trip_ms_p99'] if full else None)} ms"
    )
    return 0


def write_soak(out: Path, row: dict, rss: list, series: list, windows: list) -> None:
    """``<out>.json`` (the row and every series) and ``<out>.png``: agent memory, round-trip p99
    per 10 s window and missed actions over the soak, so growth or a queue building up shows."""
    from matplotlib.figure import Figure

    out.parent.mkdir(parents=True, exist_ok=True)
    payload = {"row": row, "agent_rss_mb": rss, "series": series, "windows": windows}
    out.with_suffix(".json").write_text(json.dumps(payload))
    fig = Figure(figsize=(7, 7))
    axes = fig.subplots(3, 1, sharex=True)
    axes[0].plot([t for t, _ in rss], [m for _, m in rss])
    axes[0].set_ylabel("agent RSS [MB]")
    axes[0].set_ylim(bottom=0)
    ends = np.cumsum([w["window_s"] for w in windows])
    axes[1].step(ends, [w["round_trip_ms_p99"] for w in windows], where="post")
    axes[1].set_ylabel("round trip p99 [ms]")
    axes[1].set_ylim(bottom=0)
    axes[2].plot([t for t, _, _ in series], [m for _, _, m in series])
    axes[2].set_ylabel("missed actions")
    axes[2].set_ylim(bottom=0)
    axes[2].set_xlabel("wall time [s] (RSS: since launch; the others: since step 0)")
    fig.suptitle(
        f"soak: {row['robots']} robots, {row['processes']} hosts, realtime 10 Hz, "
        f"{row['steps']} steps"
    )
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=110)


def write_page_soak(out: Path, row: dict, samples: list[dict]) -> None:
    """``<out>.json`` and ``<out>.png``: the dashboard's RSS, the page's JavaScript heap and the
    browser's RSS every 10 s of the soak, and the growth of each from 60 s to the end."""
    from matplotlib.figure import Figure

    keys = ("dashboard_rss_mb", "js_heap_mb", "browser_rss_mb")
    warm = [s for s in samples if s["t"] >= 60.0] or samples
    growth = {k: 100.0 * (warm[-1][k] / warm[0][k] - 1.0) if warm[0][k] else None for k in keys}
    out.with_suffix(".json").write_text(json.dumps({"row": row, "samples": samples,
                                                    "growth_pct_from_60s": growth}))  # fmt: skip
    fig = Figure(figsize=(7, 7))
    axes = fig.subplots(3, 1, sharex=True)
    labels = ("dashboard RSS [MB]", "page JS heap [MB]", "browser RSS [MB]")
    for ax, key, label in zip(axes, keys, labels, strict=True):
        ax.plot([s["t"] for s in samples], [s[key] for s in samples])
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0)
    axes[2].set_xlabel("wall time since launch [s]")
    fig.suptitle(f"dashboard open over the soak: {row['robots']} robots, realtime 10 Hz")
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=110)
    print(
        "dashboard soak, growth from 60 s to the end: "
        + ", ".join(f"{k} {_fmt(v, '+.1f')} %" for k, v in growth.items())
        + f"; frames drawn {samples[-1]['frames']}"
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--sizes", type=int, nargs="+", default=[3, 8, 16, 32, 64])
    parser.add_argument("--hosts", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--modes", nargs="+", default=["lockstep", "realtime"])
    parser.add_argument("--executor", choices=("events", "single"), default="events")
    parser.add_argument(
        "--runtimes",
        nargs="+",
        choices=("torchscript", "onnx", "numpy", "auto"),
        default=["torchscript", "onnx"],
        help="each run once per runtime (the soak: the first)",
    )
    parser.add_argument("--soak", type=float, help="one realtime run of this many seconds")
    parser.add_argument(
        "--soak-out",
        default="docs/soak",
        help="the soak's series and plot: <soak-out>.json, <soak-out>.png ('' = none)",
    )
    parser.add_argument("--json", help="also write the rows as JSON")
    parser.add_argument("--unsigned", action="store_true", help="run without a fleet key")
    parser.add_argument(
        "--dashboard", action="store_true", help="the dashboard and its page open beside each run"
    )
    args = parser.parse_args(argv)
    global UNSIGNED, DASHBOARD
    UNSIGNED, DASHBOARD = args.unsigned, args.dashboard
    for n in args.sizes:
        if n not in PRESET_FOR and n not in GRID_FOR:
            parser.error(f"fleet size {n}: choose from {sorted({*PRESET_FOR, *GRID_FOR})}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="ros_loop_") as tmp:
        if args.soak:
            return soak(args, Path(tmp))
        for robots in args.sizes:
            processes = sorted(
                {h for h in args.hosts if h <= robots} | ({robots} if robots <= 8 else set())
            )
            for count in processes:
                for mode, runtime in itertools.product(args.modes, args.runtimes):
                    per = math.ceil(robots / count)
                    row = run_once(
                        robots, per, mode, args.steps, Path(tmp), args.executor, runtime=runtime
                    )
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    print_table(rows)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
