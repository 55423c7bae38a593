"""One DDS hop there and back between two processes, per executor; and rclpy's
EventsExecutor's two defects, each shown with two bare nodes.

Round trip: this process publishes a case_msgs/Observation with a 33x30 rgb8 image (the
per-step message, 3 kB) on ``hop/ping``; a second process (this script, ``--echo``)
republishes each one on ``hop/pong``; the time from publish to the pong's callback here
is one step's two hops with their executors' wake-ups and nothing else. Both processes use
the executor named (``single``: SingleThreadedExecutor, ``events``:
rclpy.experimental.EventsExecutor spun with spin_once, as craft_sim.ros.plumbing.spin does;
``lean``: craft_sim.ros.plumbing.lean_executor.CachedWaitSetExecutor, which keeps its wait
set between waits). ``--info``: the same with both subscriptions' callbacks taking the
message info (as policy_node's and sim_node's do; the events kind's callbacks wrapped by
``spin.takes_info``, as the nodes' are: see ``--check``).

``--check``: (1) a service served by an EventsExecutor in another process that spins with
``spin()`` (no answer in 2 s) and with ``spin_once`` in a loop (answered); (2) a subscription whose
callback takes the message info, under the EventsExecutor (spin_once raises SystemError:
it passes the one tuple (msg, info)), the same wrapped by ``spin.takes_info`` (called), and
under SingleThreadedExecutor and the lean one (called).

    source scripts/ros_env.sh
    python bench/ros_hop.py [--executors single events lean] [--n 1000] [--info]
        [--rounds 3] [--check]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import numpy as np

from ros_procs import own_domain_id


KINDS = ("single", "events", "lean")


def executor(kind: str):
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor()
    if kind == "lean":
        from craft_sim.ros.plumbing.lean_executor import CachedWaitSetExecutor

        return CachedWaitSetExecutor()
    from rclpy.executors import SingleThreadedExecutor

    return SingleThreadedExecutor()


def spin_for(ex, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)


def echo(kind: str, seconds: float, info: bool) -> None:
    import rclpy
    from case_msgs.msg import Observation

    from craft_sim.ros.plumbing.spin import takes_info

    rclpy.init()
    node = rclpy.create_node("hop_echo")
    ex = executor(kind)
    pub = node.create_publisher(Observation, "hop/pong", 10)
    if info:  # the callback takes the message info (and looks at the gid, as a node would)
        sub = node.create_subscription(Observation, "hop/ping",
                                       lambda m, i: i["publisher_gid"] and pub.publish(m), 10)
        takes_info([sub])
    else:
        node.create_subscription(Observation, "hop/ping", pub.publish, 10)
    ex.add_node(node)
    spin_for(ex, seconds)
    rclpy.try_shutdown()


def round_trips(kind: str, n: int, info: bool = False) -> dict:
    import rclpy
    from case_msgs.msg import Observation

    from craft_sim.ros.plumbing.spin import takes_info

    child = subprocess.Popen([sys.executable, __file__, "--echo", kind]
                             + (["--info"] if info else []))
    try:
        rclpy.init()
        node = rclpy.create_node("hop_ping")
        ex = executor(kind)
        got: list[int] = []
        pub = node.create_publisher(Observation, "hop/ping", 10)
        if info:
            takes_info([node.create_subscription(
                Observation, "hop/pong",
                lambda _m, i: i["publisher_gid"] and got.append(time.perf_counter_ns()), 10)])
        else:
            node.create_subscription(Observation, "hop/pong",
                                     lambda _m: got.append(time.perf_counter_ns()), 10)
        ex.add_node(node)
        end = time.monotonic() + 20
        while (pub.get_subscription_count() == 0 or node.count_publishers("hop/pong") == 0) \
                and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        spin_for(ex, 0.5)
        msg = Observation()
        msg.image.height, msg.image.width, msg.image.encoding, msg.image.step = 33, 30, \
            "rgb8", 90
        msg.image.data = np.random.default_rng(0).integers(0, 255, 33 * 30 * 3,
                                                           dtype=np.uint8).tobytes()
        rtt, lost = [], 0
        for i in range(n + 50):
            k = len(got)
            t = time.perf_counter_ns()
            pub.publish(msg)
            deadline = time.monotonic() + 1.0
            while len(got) == k and time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.5)
            if len(got) == k:
                lost += 1
            elif i >= 50:  # the first 50: warm-up
                rtt.append((got[-1] - t) / 1e6)
        a = np.array(rtt)
        rebuilds = getattr(ex, "rebuilds", None)
        rclpy.try_shutdown()
        return {"executor": kind + (" +info" if info else ""), "n": len(a), "lost": lost,
                "rebuilds": rebuilds,
                **{f"p{q}_ms": round(float(np.percentile(a, q)), 3) for q in (50, 90, 99)},
                "mean_ms": round(float(a.mean()), 3)}
    finally:
        child.kill()
        child.wait()


def serve(spin: str) -> None:
    """A service on an EventsExecutor spun with `spin` ('spin' or 'spin_once')."""
    import rclpy
    from case_msgs.srv import GetEpisodeResult
    from rclpy.experimental import EventsExecutor

    rclpy.init()
    node = rclpy.create_node("hop_server")
    node.create_service(GetEpisodeResult, "hop/srv",
                        lambda _req, resp: setattr(resp, "found", True) or resp)
    ex = EventsExecutor()
    ex.add_node(node)
    if spin == "spin":
        ex.spin()  # ends on nothing but SIGKILL here
    else:
        spin_for(ex, 60.0)


def check_service(spin: str) -> str:
    """Call the service of a `serve(spin)` process (SIGKILLed after)."""
    import rclpy
    from case_msgs.srv import GetEpisodeResult
    from rclpy.executors import SingleThreadedExecutor

    child = subprocess.Popen([sys.executable, __file__, "--serve", spin])
    try:
        ctx = rclpy.Context()
        rclpy.init(context=ctx)
        node = rclpy.create_node("hop_client", context=ctx)
        cli = node.create_client(GetEpisodeResult, "hop/srv")
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        ready = cli.wait_for_service(timeout_sec=10)
        fut = cli.call_async(GetEpisodeResult.Request(episode_id=1))
        ex.spin_until_future_complete(fut, timeout_sec=2.0)
        answered = fut.done() and fut.result().found
        rclpy.try_shutdown(context=ctx)
        return f"service ready {ready}, answered within 2 s: {answered}"
    finally:
        child.kill()
        child.wait()


def check_message_info(kind: str, adapted: bool = False) -> str:
    """adapted: the callback wrapped by craft_sim.ros.plumbing.spin.takes_info."""
    import rclpy
    from std_msgs.msg import String

    from craft_sim.ros.plumbing.spin import takes_info

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("hop_info", context=ctx)
    got: list = []
    sub = node.create_subscription(String, "hop/info", lambda _m, info: got.append(info), 10)
    if adapted:
        takes_info([sub])
    pub = node.create_publisher(String, "hop/info", 10)
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        ex = EventsExecutor(context=ctx)
    elif kind == "lean":
        from craft_sim.ros.plumbing.lean_executor import CachedWaitSetExecutor

        ex = CachedWaitSetExecutor(context=ctx)
    else:
        from rclpy.executors import SingleThreadedExecutor

        ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    error = None
    for i in range(10):
        pub.publish(String(data=str(i)))
        try:
            ex.spin_once(timeout_sec=0.05)
        except Exception as e:  # noqa: BLE001 - what it raises is the finding
            error = f"{type(e).__name__}: {e}"
            break
    rclpy.try_shutdown(context=ctx)
    return f"callbacks run {len(got)}" + (f", spin_once raised {error}" if error else "")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--executors", nargs="+", default=["single", "events", "lean"],
                   choices=KINDS)
    p.add_argument("--info", action="store_true",
                   help="also each kind with message-info callbacks")
    p.add_argument("--n", type=int, default=1000, help="round trips per executor")
    p.add_argument("--rounds", type=int, default=1,
                   help="repeat the kinds this often, interleaved (the machine is noisy); "
                   "the summary is the median over rounds of each kind's p50 and p99")
    p.add_argument("--check", action="store_true", help="show the EventsExecutor defects")
    p.add_argument("--echo", help=argparse.SUPPRESS)
    p.add_argument("--serve", help=argparse.SUPPRESS)
    args = p.parse_args()
    own_domain_id()
    if args.echo:
        echo(args.echo, 60.0, args.info)
        return 0
    if args.serve:
        serve(args.serve)
        return 0
    runs = [(k, False) for k in args.executors]
    if args.info:
        runs += [(k, True) for k in args.executors]
    report: dict = {"round_trips": []}
    for rnd in range(args.rounds):
        for k, i in runs:
            r = round_trips(k, args.n, i)
            report["round_trips"].append({"round": rnd, **r})
            print(f"{r['executor']:12s} round trip p50 {r['p50_ms']:.3f} p90 "
                  f"{r['p90_ms']:.3f} p99 {r['p99_ms']:.3f} mean {r['mean_ms']:.3f} ms "
                  f"({r['n']}, lost {r['lost']})", file=sys.stderr)
    summary = {}
    for name in dict.fromkeys(r["executor"] for r in report["round_trips"]):
        rs = [r for r in report["round_trips"] if r["executor"] == name]
        summary[name] = {q: round(float(np.median([r[q] for r in rs])), 3)
                         for q in ("p50_ms", "p99_ms")}
    for name, m in summary.items():
        base = summary.get("single +info" if name.endswith("+info") else "single")
        ratio = f", single / this at p50 {base['p50_ms'] / m['p50_ms']:.2f}" if base else ""
        print(f"median of {args.rounds}: {name:12s} p50 {m['p50_ms']:.3f} p99 "
              f"{m['p99_ms']:.3f} ms{ratio}", file=sys.stderr)
    report["median_over_rounds"] = summary
    if args.check:
        report["checks"] = {
            "events: service, spin()": check_service("spin"),
            "events: service, spin_once loop": check_service("spin_once"),
            "events: callback with message info": check_message_info("events"),
            "events: the same through spin.takes_info": check_message_info("events", True),
            "single: callback with message info": check_message_info("single"),
            "lean: callback with message info": check_message_info("lean"),
        }
        for k, v in report["checks"].items():
            print(f"{k}: {v}", file=sys.stderr)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
