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
from collections.abc import Iterator
import threading
import time

import pytest
import rclpy
from rclpy.context import Context

from craft_sim.ros.plumbing.spin import (EXECUTORS, SIGNAL_SHUTDOWN_WAIT_S, await_signal_shutdown,
                                         let_go, quiet_when_stopped, stopped)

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
        try:
            assert stopped(interrupted, context)
            assert not context.ok() and time.monotonic() - start >= 0.3
        finally:
            shutdown.join()
    finally:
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


TERM_SCRIPT = textwrap.dedent("""
    import sys, time
    import rclpy
    from craft_sim.ros.plumbing.spin import spin_node

    def make():
        node = rclpy.create_node("term_probe")
        print("ready", flush=True)
        start = time.perf_counter()
        while time.perf_counter() - start < 20:  # a constructor's long Python work
            pass
        print("built", flush=True)
        return node

    sys.exit(spin_node(make, "term_probe"))
""")


def test_a_sigterm_while_the_node_is_built_stops_it_at_once():
    """SIGTERM interrupts the constructor as Ctrl-C does (spin.StopSignals): exit 0
    without waiting for it. Before, rclpy only shut the context down and the constructor
    ran to its end: policy_node loading its checkpoint took 6 to 11 s to stop, here 20."""
    proc = subprocess.Popen([sys.executable, "-c", TERM_SCRIPT], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        start = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out = proc.communicate(timeout=60)[0]
        took = time.monotonic() - start
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 0, out
    assert "built" not in out and took < 10, (took, out)


CALLBACK_SCRIPT = textwrap.dedent("""
    import os, signal, sys, time
    import rclpy
    from rclpy.node import Node
    from rcl_interfaces.srv import GetParameters
    from std_msgs.msg import String
    from craft_sim.ros.plumbing.spin import spin_node

    case = sys.argv[1]

    def make():
        node = Node("callback_stop_probe")
        pub = node.create_publisher(String, "callback_stop_probe", 10)

        def work():
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C while the callback runs
            print("signalled", flush=True)
            start = time.monotonic()
            while case == "stuck" or time.monotonic() - start < 0.5:  # its Python work
                sum(range(100))
            print("callback finished", flush=True)
            if case != "work":  # as sim_node's reset does, on a shut-down context
                pub.publish(String(data="after the stop"))
                print("published", flush=True)

        def fire():
            timer.cancel()
            if case == "late_publish":  # a timer the node creates later (sim_node's auto-reset)
                late = node.create_timer(0.01, lambda: (late.cancel(), work()))
            elif case != "service":
                work()

        def answer(request, response):
            work()
            return response

        node.create_service(GetParameters, "callback_stop_probe", answer)
        timer = node.create_timer(0.05, fire)
        print("ready", flush=True)
        return node

    sys.exit(spin_node(make, "callback_stop_probe"))
""")

CALLBACK_FAILURES = ("FATAL", "Exception in", "Traceback", "Error occurred at")


def run_callback_case(case: str, executor: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", CALLBACK_SCRIPT, case], capture_output=True,
                          text=True, timeout=60,
                          env={**os.environ, "CRAFT_ROS_EXECUTOR": executor})


# late_publish on events only: the Python executors stop before any publish ("publish").
@pytest.mark.parametrize("executor,case", [(e, c) for e in EXECUTORS for c in (
    "work", "publish", "late_publish") if e == "events" or c != "late_publish"])
def test_a_ctrl_c_inside_a_callback_is_a_quiet_stop(executor, case):
    """On the EventsExecutor (sim_node's) the callback runs on and the node stops: a
    KeyboardInterrupt raised inside a callback that its C++ loop runs was logged as a
    FATAL "Exception in 'timers' callback" with a stack, and so was the failure of a
    publish once rclpy's signal thread had shut the context down (sim_node's service
    callbacks in adversarial rounds), though nothing had failed; also in a timer the node
    created after it was built. The Python executors stop at once."""
    out = run_callback_case(case, executor)
    assert out.returncode == 0, out.stdout + out.stderr
    for bad in CALLBACK_FAILURES:
        assert bad not in out.stderr, out.stderr
    if executor == "events":
        assert "signalled\ncallback finished" in out.stdout, out.stdout + out.stderr
        if case != "work":  # the publish failed on the shut-down context, and said so
            assert "published" not in out.stdout, out.stdout
            assert "a timer callback was cut short by the shutdown" in out.stderr, out.stderr


def test_a_service_cut_short_by_a_ctrl_c_sends_no_answer(probe_context):
    """A request whose callback a Ctrl-C cuts short (EventsExecutor) gets no answer, not a
    blank response (run_episodes took one for a refused reset), and nothing is logged as
    FATAL."""
    from rcl_interfaces.srv import GetParameters

    proc = subprocess.Popen([sys.executable, "-c", CALLBACK_SCRIPT, "service"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "CRAFT_ROS_EXECUTOR": "events"})
    try:
        assert proc.stdout.readline().strip() == "ready"
        node = rclpy.create_node("callback_stop_client", context=probe_context)
        try:
            client = node.create_client(GetParameters, "callback_stop_probe")
            assert client.wait_for_service(timeout_sec=20)
            future = client.call_async(GetParameters.Request())
            executor = rclpy.executors.SingleThreadedExecutor(context=probe_context)
            executor.add_node(node)
            deadline = time.monotonic() + 20
            while proc.poll() is None and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
            for _ in range(10):  # an answer sent at the last moment is on its way
                executor.spin_once(timeout_sec=0.05)
            executor.shutdown()
        finally:
            node.destroy_node()
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 0, out + err
    assert "signalled\ncallback finished" in out, out + err
    assert not future.done(), future.result()
    for bad in CALLBACK_FAILURES:
        assert bad not in err, err
    assert "a service callback was cut short by the shutdown" in err, err


@pytest.fixture
def probe_context() -> Iterator[Context]:
    context = Context()
    rclpy.init(context=context)
    try:
        yield context
    finally:
        context.try_shutdown()


def test_a_second_ctrl_c_interrupts_a_callback_that_does_not_return():
    """The stop the EventsExecutor's loop waits for (above) does not wait for ever: a
    second Ctrl-C, once the first has waited SIGNAL_SHUTDOWN_WAIT_S, interrupts the
    callback; one sooner does not."""
    proc = subprocess.Popen([sys.executable, "-c", CALLBACK_SCRIPT, "stuck"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "CRAFT_ROS_EXECUTOR": "events"})
    try:
        lines = [proc.stdout.readline().strip() for _ in range(3)]
        assert lines[0] == "ready" and lines[1].endswith("executor: events"), lines
        assert lines[2] == "signalled", lines
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)  # too soon: ignored
        time.sleep(SIGNAL_SHUTDOWN_WAIT_S + 0.5)
        assert proc.poll() is None  # the callback still runs
        proc.send_signal(signal.SIGINT)
        out = proc.communicate(timeout=30)[0]
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 0, out
    assert "callback finished" not in out, out
    assert "a timer callback was cut short by the shutdown" in out, out


def test_a_quiet_callback_still_raises_while_the_context_is_up():
    """quiet_when_stopped only quiets a failure once the context is shut down (a service's
    callback cut short then returns None: no answer); a timer created later is covered,
    and a callback is wrapped once."""
    from rcl_interfaces.srv import GetParameters

    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node("quiet_probe", context=context)
    try:
        calls = []

        def answer(request, response):
            calls.append(request)
            raise ValueError("a real bug")

        def tick():
            raise ValueError("a timer bug")

        service = node.create_service(GetParameters, "quiet_probe", answer)
        timer = node.create_timer(10.0, tick)
        quiet_when_stopped(node, context)
        request, response = GetParameters.Request(), GetParameters.Response()
        with pytest.raises(ValueError, match="a real bug"):
            service.callback(request, response)
        with pytest.raises(ValueError, match="a timer bug"):
            timer.callback()
        late = node.create_timer(10.0, tick)
        assert getattr(late.callback, "quiet_when_stopped", False)
        wrapped = timer.callback
        quiet_when_stopped(node, context)
        assert timer.callback.__wrapped__ is wrapped.__wrapped__  # not wrapped twice
        context.shutdown()
        assert service.callback(request, response) is None  # no answer is sent
        assert timer.callback() is None and late.callback() is None
        assert calls == [request, request]
    finally:
        node.destroy_node()
        context.try_shutdown()


def test_a_ctrl_c_during_the_cleanup_skips_no_step():
    """spin_node's cleanup (let_go): a real SIGINT raised inside a step (here the first
    step sends it to this process) makes that step run again and the next one still run,
    and SIGINT is ignored from then on. Once the context is shut down (a stop is known)
    SIGINT is ignored before the first step, so the same signal interrupts nothing."""
    for shut_down, interrupted, runs in ((False, True, ["shutdown", "shutdown", "destroy"]),
                                         (True, False, ["shutdown", "destroy"])):
        calls: list[str] = []

        def shutdown():
            calls.append("shutdown")
            if len(calls) == 1:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(1.0)  # the KeyboardInterrupt is raised here, if SIGINT is handled

        context = Context()
        rclpy.init(context=context)
        before = signal.signal(signal.SIGINT, signal.default_int_handler)
        try:
            if shut_down:
                context.shutdown()
            start = time.monotonic()
            assert let_go([shutdown, lambda: calls.append("destroy")], context) is interrupted
            assert calls == runs
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            assert signal.getsignal(signal.SIGTERM) is signal.SIG_IGN  # (conftest restores)
            if not interrupted:  # it waited out its grace period
                assert time.monotonic() - start >= 1.0
        finally:
            signal.signal(signal.SIGINT, before)
            context.try_shutdown()


# Ctrl-C for real. rclpy's signal thread is put on SCHED_IDLE, so that the busy main thread
# (a callback that keeps it in Python) usually gets ahead of it, as it did once in CI: the
# child reports the context's state wherever it lets go of something (the executor, the
# node) and where it leaves rclpy.init(). Measured against the code before the fix: all six
# cases failed; against its first form (a wait only where the spin's exception was caught),
# both while_starting cases failed, and twice on lean in 1 of 20 runs.
SIGINT_SCRIPT = textwrap.dedent("""
    import os, sys, time
    import rclpy
    import rclpy.context
    import rclpy.executors
    import rclpy.node
    from craft_sim.ros.plumbing import spin

    case = sys.argv[1]
    install = rclpy.install_signal_handlers

    def idled(options):  # rclpy.init() starts the signal thread here
        before = set(os.listdir("/proc/self/task"))
        install(options)
        for tid in set(os.listdir("/proc/self/task")) - before:
            os.sched_setscheduler(int(tid), os.SCHED_IDLE, os.sched_param(0))

    rclpy.install_signal_handlers = idled

    def reporting(cls, name, what):
        method = getattr(cls, name)

        def reported(self, *args, **kwargs):
            context = self if what == "exit" else rclpy.utilities.get_default_context()
            print(f"{what} with ok={context.ok()}", flush=True)
            return method(self, *args, **kwargs)

        setattr(cls, name, reported)

    reporting(rclpy.context.Context, "try_shutdown", "exit")
    reporting(rclpy.node.Node, "destroy_node", "destroy_node")
    reporting(rclpy.executors.Executor, "shutdown", "executor.shutdown")

    if case == "while_starting":  # Ctrl-C while the executor is made
        make_executor = spin.make_executor

        def slow(kind):
            print("ready", flush=True)
            time.sleep(1.0)
            return make_executor(kind)

        spin.make_executor = slow

    def make():
        node = rclpy.create_node("sigint_probe")

        def busy():
            t = time.perf_counter()
            while time.perf_counter() - t < 0.02:
                pass

        node.create_timer(0.021, busy)
        if case != "while_starting":
            print("ready", flush=True)
        return node

    rc = spin.spin_node(make, "sigint_probe")
    if case == "term_after":  # what is left after the return: the interpreter's exit
        print("returned", flush=True)
        time.sleep(0.5)
    sys.exit(rc)
""")


@pytest.mark.parametrize("case", ["once", "twice", "while_starting", "term_after"])
@pytest.mark.parametrize("executor", ["single", "lean", "events"])  # the nodes' defaults
def test_a_real_sigint_lets_go_only_once_the_context_is_shut_down(executor, case):
    for i in range(2):
        proc = subprocess.Popen([sys.executable, "-c", SIGINT_SCRIPT, case],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                env={**os.environ, "CRAFT_ROS_EXECUTOR": executor})
        try:
            lines: list[str] = []
            while not lines or lines[-1] != "ready":
                line = proc.stdout.readline()
                assert line, "".join(lines)
                lines.append(line.strip())
            time.sleep(0.1 + 0.03 * i)
            proc.send_signal(signal.SIGINT)
            if case == "twice":  # a terminal's Ctrl-C and the one ros2 run forwards
                time.sleep(0.003)
                proc.send_signal(signal.SIGINT)
            if case == "term_after":  # a process manager's SIGTERM after the Ctrl-C
                while lines[-1] != "returned":
                    line = proc.stdout.readline()
                    assert line, "".join(lines)
                    lines.append(line.strip())
                proc.send_signal(signal.SIGTERM)
            out = "\n".join(lines) + "\n" + proc.communicate(timeout=30)[0]
        finally:
            proc.kill()
            proc.wait()
        assert proc.returncode == 0, out
        reports = [line for line in out.splitlines() if " with ok=" in line]
        assert reports[-1] == "exit with ok=False", out
        assert all(line.endswith("ok=False") for line in reports), out
        # twice: the second Ctrl-C is ignored once the stop is known (let_the_stop_finish);
        # before that it cut the cleanup short (CI: no exit report) or killed the process
        # after it (exit -2), in 1 of 6 to 20 runs of these cases. term_after: a SIGTERM
        # once spin_node has returned is ignored too; before, it killed the process (-15).
        assert "destroy_node with ok=False" in reports, out
