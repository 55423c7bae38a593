"""The one `main()` shape of the package's nodes (as demo_nodes_py's): init, build the node
(a refused parameter exits 2 with the reason), spin until Ctrl-C or shutdown, exit 0.

The executor: each node has a default (``default``: sim_node ``events``, the others
``lean``); ``CRAFT_ROS_EXECUTOR`` = ``single`` (rclpy's SingleThreadedExecutor, what
``rclpy.spin`` uses), ``multi`` (MultiThreadedExecutor, 2 threads), ``events``
(rclpy.experimental.EventsExecutor, in C++) or ``lean`` (``lean_executor.
CachedWaitSetExecutor``: single-threaded, keeps its wait set between waits, gives the
message info) overrides it for every node; ``bench/profile_ros_step.py --executors`` and
``bench/ros_hop.py`` compare them.

The EventsExecutor of these wheels (rclpy 9.1.2) has two defects, both reproduced with
two bare nodes (``bench/ros_hop.py --check``): its ``spin()`` never runs a service callback
(nor answers SIGINT or SIGTERM), while ``spin_once`` in a loop does, so it is spun that
way here; and it calls a callback that takes the message info (the publisher's gid) with
ONE argument, the tuple (msg, info), where the other executors pass two: the callback's
TypeError surfaces from ``spin_once`` as ``SystemError: null argument to internal
routine``. ``takes_info`` makes such a subscription's callback right for every executor
(sim_node's and policy_node's), so every node runs on every kind. Where it works it pays:
a 3 kB message there and back between two processes takes 0.10 ms at p50 against 0.39 ms
with SingleThreadedExecutor (docs/benchmarks.md).
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator

import rclpy
from rclpy.context import Context
from rclpy.executors import (Executor, ExternalShutdownException, MultiThreadedExecutor,
                             SingleThreadedExecutor)
from rclpy.impl.rcutils_logger import RcutilsLogger
from rclpy.node import Node
from rclpy.subscription import Subscription

from .params import ConfigError

EXECUTOR_ENV = "CRAFT_ROS_EXECUTOR"
EXECUTORS = ("single", "multi", "events", "lean")
# lean: the loop met issue 11's targets (>= 400 steps/s, p99 <= 5 ms) with it on the policy
# in 4 of 4 quiet windows, against 2 of 6 with single (docs/benchmarks.md, "A lean
# executor"). ``CRAFT_ROS_EXECUTOR=single`` gives rclpy's own loop back.
DEFAULT_EXECUTOR = "lean"
# How long a stop waits for rclpy's signal thread to shut the context down
# (await_signal_shutdown); it takes milliseconds.
SIGNAL_SHUTDOWN_WAIT_S = 2.0
# What stops a node (rclpy's handlers shut the context down on either).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def make_executor(kind: str) -> Executor:
    if kind == "single":
        return SingleThreadedExecutor()
    if kind == "multi":
        return MultiThreadedExecutor(num_threads=2)
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor()
    if kind == "lean":
        from .lean_executor import CachedWaitSetExecutor

        return CachedWaitSetExecutor()
    raise ValueError(f"{EXECUTOR_ENV} must be one of {list(EXECUTORS)}, got {kind!r}")


def takes_info(subscriptions: Iterable[Subscription]) -> None:
    """Make each subscription's callback ``(msg, info)`` callable by every executor: the
    EventsExecutor passes the one tuple (msg, info), the others two arguments (see above).
    The wrapper keeps the callback's signature, from which rclpy reads that it wants the
    info."""
    for sub in subscriptions:
        callback = sub.callback

        def either(*args, callback=callback):
            return callback(*(args[0] if len(args) == 1 else args))

        either.__signature__ = inspect.signature(callback)  # type: ignore[attr-defined]
        sub.callback = either


# What quiet_when_stopped covers: the kinds of a node's entities with a callback (its
# ``services`` ..., made by ``create_service`` ...).
QUIET_KINDS = ("service", "subscription", "timer")


def quiet_when_stopped(node: Node, context: Context) -> None:
    """For the EventsExecutor only: make each callback of `node` (its services,
    subscriptions and timers, those it creates later included: sim_node's auto-reset and
    held-step timers) that fails once `context` is shut down (a stop) log one line and
    return None, instead of raising into the executor's C++ loop, which logs any exception
    as a FATAL "Exception in 'services' callback" with a stack before passing it on. A
    Ctrl-C that lands in sim_node's reset shuts the context down under it (rclpy's signal
    thread) and its next publish fails ("publisher's context is invalid"): 24 of 30 stops
    under a service flood in an adversarial round. A failure while the context is up still
    raises. A service's callback returning None sends no answer (rclpy's send_response
    refuses it, outside the callback, and spin_node takes that as the stop it is), so a
    client never gets a blank response for a request cut short. The Python executors need
    none of it: they log nothing and let spin_node judge the exception (`stopped`)."""
    logger = node.get_logger()
    for kind in QUIET_KINDS:
        for entity in getattr(node, f"{kind}s"):
            entity.callback = _quiet(entity.callback, kind, context, logger)
        create = getattr(node, f"create_{kind}")

        def create_quiet(*args, create=create, kind=kind, **kwargs):
            entity = create(*args, **kwargs)
            entity.callback = _quiet(entity.callback, kind, context, logger)
            return entity

        setattr(node, f"create_{kind}", create_quiet)


def _quiet(callback: Callable, kind: str, context: Context, logger: RcutilsLogger
           ) -> Callable:
    if getattr(callback, "quiet_when_stopped", False):
        return callback

    # functools.wraps keeps the signature, from which the EventsExecutor reads whether a
    # timer takes its TimerInfo (passed by position there) and rclpy a subscription's info.
    @functools.wraps(callback)
    def quiet(*args, **kwargs):
        try:
            return callback(*args, **kwargs)
        except (Exception, KeyboardInterrupt) as e:
            if context.ok():
                raise
            logger.info(f"stopping: a {kind} callback was cut short by the shutdown "
                        f"({type(e).__name__}: {e})")
            return None

    quiet.quiet_when_stopped = True  # type: ignore[attr-defined]
    return quiet


def stopped(exc: BaseException, context: Context) -> bool:
    """Whether `exc`, raised while a node is built or spun, is Ctrl-C (SIGINT or SIGTERM)
    and not a failure. Two shapes besides KeyboardInterrupt and ExternalShutdownException:
    rclpy's signal handler shut the context down and the next rcl call failed ("context is
    not valid", an RCLError); or the KeyboardInterrupt was raised inside Python code that a
    C call ran (a message's ``__init__`` while ``service_take_request`` converts a request),
    and the call returned it as the cause of a SystemError.

    For a stop it first waits, up to SIGNAL_SHUTDOWN_WAIT_S, for the context to be shut
    down (`await_signal_shutdown`): call it before destroying anything."""
    while True:
        try:
            stop = is_stop(exc, context)
            if stop:
                await_signal_shutdown(context)
            return stop
        except KeyboardInterrupt:  # a second Ctrl-C while it looked or waited: a stop
            exc = KeyboardInterrupt()


def is_stop(exc: BaseException | None, context: Context) -> bool:
    """Whether `exc` is (or was caused by) a stop: the context shut down, a Ctrl-C, an
    external shutdown (`stopped` without the wait)."""
    if not context.ok():
        return True
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, (KeyboardInterrupt, ExternalShutdownException)):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


def await_signal_shutdown(context: Context, timeout: float = SIGNAL_SHUTDOWN_WAIT_S) -> bool:
    """Wait until `context` is shut down, at most `timeout` s; whether it is.

    On SIGINT rclpy does two things at once: Python raises KeyboardInterrupt in the main
    thread at its next bytecode, and rclpy's own signal thread triggers the executors' guard
    conditions and then shuts the contexts down (5 to 10 ms later with both cores busy). A
    main() that destroys its node and leaves ``rclpy.init()`` meanwhile runs the context's
    cleanup (destroy the nodes, rcl_shutdown, rcl_logging_fini) beside that thread:
    tests/lean_node.py segfaulted in rclpy_logging_fini on SIGINT once in CI and in 1 of 150
    runs of its test with both cores busy. Once the context is shut down, that cleanup is
    skipped (tests/test_ros_spin_stop.py). A second Ctrl-C (a terminal's, besides the one
    ``ros2 run`` forwards) does not cut the wait short. A KeyboardInterrupt that no signal
    raised costs the whole `timeout`."""
    deadline = None
    while True:
        try:
            if deadline is None:
                deadline = time.monotonic() + timeout
            while context.ok():
                if time.monotonic() >= deadline:
                    return False
                time.sleep(0.001)
            return True
        except KeyboardInterrupt:
            continue


def spin_node(make: Callable[[], Node], name: str, args: list[str] | None = None,
              default: str = DEFAULT_EXECUTOR) -> int:
    """Run the node `make` builds with its executor: `default`, unless CRAFT_ROS_EXECUTOR
    names another. A callback that takes the message info must be wrapped with
    ``takes_info`` (see above)."""
    kind = os.environ.get(EXECUTOR_ENV) or default
    if kind not in EXECUTORS:
        print(f"{name}: refused: {EXECUTOR_ENV} must be one of {list(EXECUTORS)}, got "
              f"{kind!r}", file=sys.stderr)
        return 2
    context = rclpy.utilities.get_default_context()  # the one rclpy.init() initializes
    stop = False
    previous = STOP.install()
    try:
        rc, stop = _spin_node(make, name, args, kind, context)
        return rc
    except (KeyboardInterrupt, ExternalShutdownException):
        stop = True
        return 0
    finally:
        if stop:
            let_the_stop_finish()
        else:
            for signum, handler in previous.items():
                signal.signal(signum, handler)


class StopSignals:
    """The Python handler of SIGINT and SIGTERM while a node runs, installed before
    ``rclpy.init()`` so that rclpy's own handler (which has its signal thread shut the
    context down) chains to it; in which order the two take effect is not fixed
    (`await_signal_shutdown`).

    Outside `deferred()` it raises KeyboardInterrupt, as Python's SIGINT handler does; for
    SIGTERM that is what makes a node still being built stop at once (policy_node loading
    its checkpoint waited 6 to 11 s for its constructor in an adversarial round).

    Inside `deferred()` (the EventsExecutor's spin loop) it only notes the stop, and the
    loop ends on it: a KeyboardInterrupt raised inside a callback that the C++ executor
    runs is caught there and logged as a FATAL "Exception in 'services' callback" with a
    stack (7 of 36 stops of sim_node under a service flood), though nothing had failed.
    A second signal more than SIGNAL_SHUTDOWN_WAIT_S after the first raises all the same,
    so a callback that never returns can still be interrupted."""

    def __init__(self) -> None:
        self._deferring = False
        self.pending_since: float | None = None

    def install(self) -> dict[int, object]:
        """Install the handler for both signals; the handlers that were there before
        (none off the main thread, where signals do not go)."""
        if threading.current_thread() is not threading.main_thread():
            return {}
        return {signum: signal.signal(signum, self._handle) for signum in STOP_SIGNALS}

    @contextlib.contextmanager
    def deferred(self) -> Iterator[StopSignals]:
        """Note SIGINT and SIGTERM instead of raising, inside the block; a signal noted
        there raises KeyboardInterrupt when the block ends."""
        self._deferring, self.pending_since = True, None
        try:
            yield self
        finally:
            self._deferring = False
        if self.pending_since is not None:
            raise KeyboardInterrupt

    def _handle(self, _signum: int, _frame: object) -> None:
        if not self._deferring:
            raise KeyboardInterrupt
        now = time.monotonic()
        if self.pending_since is None:
            self.pending_since = now
        elif now - self.pending_since > SIGNAL_SHUTDOWN_WAIT_S:
            raise KeyboardInterrupt


STOP = StopSignals()


def _spin_node(make: Callable[[], Node], name: str, args: list[str] | None, kind: str,
               context: Context) -> tuple[int, bool]:
    """spin_node's work: (exit status, whether it was a stop)."""
    stop = False
    try:
        with rclpy.init(args=args):
            node: Node | None = None
            executor: Executor | None = None
            try:
                try:
                    node = make()
                except ConfigError as e:
                    print(f"{name}: refused: {e}", file=sys.stderr)
                    return 2, False
                executor = make_executor(kind)
                if kind == "events":
                    quiet_when_stopped(node, context)
                executor.add_node(node)
                node.get_logger().info(f"executor: {kind}")
                if kind == "events":
                    # Its spin() runs no service callback (and no signal handler): see above.
                    # Ctrl-C only ends the loop (STOP.deferred), not the callback it lands in.
                    with STOP.deferred() as signals:
                        while context.ok() and signals.pending_since is None:
                            executor.spin_once(timeout_sec=0.1)
                else:
                    executor.spin()
                # spin() also returns when rclpy's signal thread shut the context down
                # before the main thread's KeyboardInterrupt was raised: a stop too
                # (let_go below then ignores further signals).
                stop = not context.ok()
            except (Exception, KeyboardInterrupt) as e:
                # Ctrl-C anywhere in there (while the node is built, its next rcl call fails
                # with "context is not valid"): a stop, once rclpy has shut the context down.
                if not stopped(e, context):
                    raise
                stop = True
                let_the_stop_finish()
            finally:
                # After stopped()'s wait. One order for every executor, as demo_nodes_py's
                # main(): the executor lets go of the entities it holds (lean keeps their
                # handles in use between waits), then the node is destroyed here, not in the
                # context's cleanup.
                steps = ([executor.shutdown] if executor is not None else []) + (
                    [node.destroy_node] if node is not None else [])
                stop = let_go(steps, context) or stop
    except (KeyboardInterrupt, ExternalShutdownException):
        stop = True
    return 0, stop  # spin_node ignores further signals after a stop


def let_go(steps: list[Callable[[], object]], context: Context) -> bool:
    """Run the cleanup `steps` in order, each to its end, whatever Ctrl-C does meanwhile;
    whether one came (a stop). A KeyboardInterrupt can still be raised once the spin is
    over and before `let_the_stop_finish` ignores SIGINT: the first Ctrl-C's own, when
    rclpy's signal thread shut the context down and spin() returned first, or a second
    one. Escaping here it skipped the rest of the cleanup (tests/test_ros_spin_stop.py's
    ``twice`` cases: no destroy_node, once in a full run with both cores busy); here the
    step it cut short runs again (an executor's shutdown and a node's destroy_node may
    run twice) and the others follow."""
    interrupted = False
    while steps:
        try:
            if not context.ok():
                let_the_stop_finish()
            steps[0]()
            steps.pop(0)
        except KeyboardInterrupt:
            interrupted = True
            let_the_stop_finish()
    return interrupted


def let_the_stop_finish() -> None:
    """Ignore any further SIGINT and SIGTERM: once a stop has shut the context down, only
    the bounded cleanup is left (the executor, the node, leaving ``rclpy.init()``, the
    interpreter's exit). A second Ctrl-C (a terminal's, besides the one ``ros2 run``
    forwards) would otherwise cut the cleanup short, escape ``main()``, or land after
    Python's finalization has put SIGINT back to its default action, which kills the
    process: exit status -2, measured in tests/test_ros_spin_stop.py's ``twice`` cases,
    once in CI and in 1 of 14 local runs. A SIGTERM after the stop (a process manager's,
    after the Ctrl-C) killed it the same way (-15) in about half of such runs of an
    adversarial round, since leaving ``rclpy.init()`` puts SIGTERM's default back. Called
    again once ``rclpy.init()`` is left, since rclpy puts back the handlers it found on
    leaving. rclpy's own handler has done its work by then: it shut the context down.
    SIG_IGN and not a Python no-op, since finalization resets the latter. A SIGKILL still
    ends a cleanup that does not."""
    if threading.current_thread() is threading.main_thread():
        for signum in STOP_SIGNALS:
            signal.signal(signum, signal.SIG_IGN)
