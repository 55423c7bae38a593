"""What `spin_node` (craft_sim.ros.plumbing.spin) counts as a stop (exit 0) and what as a
failure, on every executor: Ctrl-C that lands inside a C call comes back as a SystemError
caused by KeyboardInterrupt (an attack SIGINTed reference_server on lean during a service
flood: exit 1 in 3 of 58 stops); Ctrl-C while the node is being built makes its next rcl
call fail with "context is not valid". A real error in a callback still exits non-zero.

Each case runs `spin_node` in a fresh process (it calls rclpy.init itself) with a real
node whose one-shot timer does the damage.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import pytest
import rclpy
from rclpy.context import Context

from craft_sim.ros.plumbing.spin import EXECUTORS, await_signal_shutdown, stopped

SCRIPT = textwrap.dedent("""
    import sys
    import rclpy
    from rclpy.node import Node
    from craft_sim.ros.plumbing.spin import spin_node

    case = sys.argv[1]

    def make():
        if case == "stop_while_built":
            rclpy.shutdown()  # as rclpy's SIGINT handler does, before the node exists
        node = Node("spin_stop_probe")

        def fire():
            timer.cancel()
            if case == "interrupt_in_c_call":
                try:
                    raise KeyboardInterrupt
                except KeyboardInterrupt as e:
                    # what CPython makes of a C call that returns with an exception set
                    raise SystemError("service_take_request returned a result with an "
                                      "exception set") from e
            raise ValueError("a real bug in a callback")

        timer = node.create_timer(0.05, fire)
        return node

    sys.exit(spin_node(make, "spin_stop_probe"))
""")


def run_case(case: str, executor: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", SCRIPT, case], capture_output=True,
                          text=True, timeout=60,
                          env={**os.environ, "CRAFT_ROS_EXECUTOR": executor})


@pytest.mark.parametrize("executor", EXECUTORS)
def test_an_interrupt_that_comes_back_from_a_c_call_is_a_stop(executor):
    out = run_case("interrupt_in_c_call", executor)
    assert out.returncode == 0, out.stderr


@pytest.mark.parametrize("executor", ["single", "lean"])
def test_a_stop_while_the_node_is_built_is_a_stop(executor):
    out = run_case("stop_while_built", executor)
    assert out.returncode == 0, out.stderr


@pytest.mark.parametrize("executor", ["single", "lean"])
def test_a_real_error_in_a_callback_is_still_a_failure(executor):
    out = run_case("bug", executor)
    assert out.returncode != 0
    assert "ValueError: a real bug in a callback" in out.stderr


def test_stopped_follows_the_cause_chain():
    try:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as k:
            raise SystemError("returned a result with an exception set") from k
    except SystemError as e:
        interrupted = e
    context = Context()
    rclpy.init(context=context)
    try:
        assert not stopped(ValueError("bug"), context)
        # A stop returns once the context is shut down: here by a thread, as rclpy's signal
        # thread does a few ms after SIGINT's KeyboardInterrupt.
        shutdown = threading.Timer(0.3, context.shutdown)
        start = time.monotonic()
        shutdown.start()
        assert stopped(interrupted, context)
        assert not context.ok() and time.monotonic() - start >= 0.3
    finally:
        shutdown.join()
        context.try_shutdown()
    # Whatever fails once the context is shut down is the shutdown's doing.
    assert stopped(ValueError("context is not valid"), context)


def test_the_wait_for_a_signal_shutdown_is_bounded():
    context = Context()
    rclpy.init(context=context)
    try:
        start = time.monotonic()
        assert not await_signal_shutdown(context, timeout=0.2)
        assert 0.2 <= time.monotonic() - start < 5 and context.ok()
    finally:
        context.shutdown()
    assert await_signal_shutdown(context, timeout=0.0)


# Ctrl-C for real, while the main thread runs Python (a callback that keeps it busy): the
# process leaves rclpy.init() only once rclpy's signal thread has shut the context down,
# so the context's cleanup, which raced that thread (a segfault in rclpy_logging_fini,
# once in CI), is skipped. What the child reports is the context at that exit.
SIGINT_SCRIPT = textwrap.dedent("""
    import sys, time
    import rclpy
    import rclpy.context
    from craft_sim.ros.plumbing.spin import spin_node

    try_shutdown = rclpy.context.Context.try_shutdown

    def reported(self):
        print(f"ok at exit: {self.ok()}", flush=True)
        try_shutdown(self)

    rclpy.context.Context.try_shutdown = reported

    def make():
        node = rclpy.create_node("sigint_probe")

        def busy():
            t = time.perf_counter()
            while time.perf_counter() - t < 0.02:
                pass

        node.create_timer(0.021, busy)
        print("ready", flush=True)
        return node

    sys.exit(spin_node(make, "sigint_probe"))
""")


@pytest.mark.parametrize("executor", ["single", "lean"])
def test_a_real_sigint_leaves_once_the_context_is_shut_down(executor):
    for i in range(5):  # before the fix: 'ok at exit: True' in about 1 of 18
        proc = subprocess.Popen([sys.executable, "-c", SIGINT_SCRIPT], stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True,
                                env={**os.environ, "CRAFT_ROS_EXECUTOR": executor})
        try:
            lines = []
            while not lines or lines[-1] != "ready":
                line = proc.stdout.readline()
                assert line, "".join(lines)
                lines.append(line.strip())
            time.sleep(0.1 + 0.03 * i)
            proc.send_signal(signal.SIGINT)
            out = proc.communicate(timeout=30)[0]
        finally:
            proc.kill()
            proc.wait()
        assert proc.returncode == 0, out
        assert "ok at exit: False" in out, out
