"""A single-threaded rclpy executor that keeps its wait set between waits.

rclpy's SingleThreadedExecutor rebuilds everything on every ``spin_once``
(``Executor._wait_for_ready_callbacks``): it gathers the nodes' entities through
``can_execute`` filters, enters every handle's context, creates a Timer for the timeout,
builds a new ``WaitSet``, and wraps each ready callback in a ``Task`` whose handler triggers
the executor's guard condition twice, so the next wait wakes at once and rebuilds again.
:class:`CachedWaitSetExecutor` does that work once, and again only when something changed
(a node or an entity added or removed: ``add_node``, ``remove_node`` and ``Executor.wake``,
which every ``Node.create_*`` and ``destroy_*`` calls, mark it stale). A wait is then
``clear_entities``, the ``add_*`` calls and ``wait`` with the time left; each ready
entity's callback is called directly: the message taken with its info (a callback that
takes it gets the ``MessageInfo`` dict with ``publisher_gid``, as two arguments, as the
SingleThreadedExecutor passes them), services answered, client responses set on their
futures, timers, guard conditions and waitables (QoS events) run.

What is the same as SingleThreadedExecutor: every kind of entity, the parameter services,
futures and ``create_task`` (done callbacks of a client's future run as tasks, as there),
``spin_until_future_complete``, SIGINT/SIGTERM (the context's shutdown ends ``spin`` with
``ExternalShutdownException``), callback exceptions raised from ``spin_once``. What differs:
single-threaded only (use it from one thread); callback groups are not consulted (one
thread runs each plain callback to its end anyway; a coroutine callback suspended on a
future does not keep the rest of its mutually exclusive group waiting); a ``spin_once``
runs every callback that was ready after one wait, not one.

The cached entities' handles stay entered (in use) until the next rebuild or shutdown, so
that what the wait set points at cannot be destroyed under it (rclpy's handles defer a
destroy until they are no longer in use; a destroy calls ``wake``, so the next wait
rebuilds and lets go of it).
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Callable
from contextlib import ExitStack
from typing import Any

from rclpy.context import Context
from rclpy.exceptions import InvalidHandle, TimerCancelledError
from rclpy.executors import Executor, ExternalShutdownException, TimeoutObject
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.subscription import Subscription
from rclpy.task import Future, Task
from rclpy.timer import Timer, TimerInfo
from rclpy.utilities import timeout_sec_to_nsec
from rclpy.waitable import NumberOfEntities

__all__ = ["CachedWaitSetExecutor"]


def _timer_info_arg(callback: Callable[..., Any]) -> str | None:
    """The name of the callback's parameter annotated TimerInfo, as rclpy passes it."""
    try:
        params = inspect.signature(callback).parameters.values()
    except (TypeError, ValueError):
        return None
    return next((p.name for p in params if p.annotation in (TimerInfo, "TimerInfo")), None)


class CachedWaitSetExecutor(Executor):
    """Single-threaded executor whose entity lists and wait set live until they change."""

    def __init__(self, *, context: Context | None = None) -> None:
        super().__init__(context=context)
        self._pinned = ExitStack()
        self._dirty = True
        self._spinning = False
        self._wait_set: Any = None
        self.rebuilds = 0  # how often the wait set was built (bench/ros_hop.py reports it)
        self._subs: list[Subscription[Any]] = []
        self._timers: list[Timer] = []
        self._clients: list[Any] = []
        self._services: list[Any] = []
        self._node_guards: list[Any] = []
        self._guard_handles: list[Any] = []
        self._waitables: list[Any] = []
        self._timer_args: dict[int, tuple[Callable[..., Any], str | None]] = {}

    # -- the cache ---------------------------------------------------------------------

    def wake(self) -> None:
        self._dirty = True  # before the trigger: the woken wait must see it
        super().wake()

    # rclpy's add_node / remove_node trigger the guard condition without wake().
    def add_node(self, node: Node) -> bool:
        self._dirty = True
        return super().add_node(node)

    def remove_node(self, node: Node) -> None:
        self._dirty = True
        super().remove_node(node)

    def _release(self) -> None:
        self._pinned.close()
        self._pinned = ExitStack()
        self._wait_set = None
        self._dirty = True

    def _rebuild(self) -> None:
        self._release()
        self._dirty = False
        stack = self._pinned
        subs, timers, clients, services, guards, waitables = [], [], [], [], [], []

        def pin(entity: Any, into: list[Any]) -> None:
            try:
                stack.enter_context(entity.handle)
            except InvalidHandle:  # destroyed since the node listed it
                return
            into.append(entity)

        for node in self.get_nodes():
            for sub in node.subscriptions:
                pin(sub, subs)
            for tmr in node.timers:
                pin(tmr, timers)
            for cli in node.clients:
                pin(cli, clients)
            for srv in node.services:
                pin(srv, services)
            for gc in node.guards:
                pin(gc, guards)
            for wt in node.waitables:
                try:
                    stack.enter_context(wt)
                except InvalidHandle:
                    continue
                waitables.append(wt)
        own = [gc for gc in (self._guard, self._sigint_gc) if gc is not None]
        guard_handles = []
        for gc in guards + own:
            try:
                stack.enter_context(gc.handle)
            except InvalidHandle:
                continue
            guard_handles.append(gc.handle)
        if self._context.handle is None:
            raise RuntimeError("Cannot enter context if context is None")
        stack.enter_context(self._context.handle)
        count = NumberOfEntities(len(subs), len(guard_handles), len(timers), len(clients),
                                 len(services))
        for wt in waitables:
            count += wt.get_num_entities()
        self._wait_set = _rclpy.WaitSet(
            count.num_subscriptions, count.num_guard_conditions, count.num_timers,
            count.num_clients, count.num_services, count.num_events, self._context.handle)
        self._subs, self._timers, self._clients, self._services = subs, timers, clients, \
            services
        self._node_guards, self._guard_handles, self._waitables = guards, guard_handles, \
            waitables
        # Forget destroyed timers (sim_node makes and destroys one per episode).
        live = {id(t) for t in timers}
        self._timer_args = {k: v for k, v in self._timer_args.items() if k in live}
        self.rebuilds += 1

    # -- spinning ------------------------------------------------------------------------

    def spin_once(self, timeout_sec: float | None = None) -> None:
        self._spin_once(timeout_sec, None)

    def spin_once_until_future_complete(
            self, future: Future[Any], timeout_sec: float | TimeoutObject | None = None) -> None:
        future.add_done_callback(lambda _f: self.wake())
        self._spin_once(timeout_sec, future.done)

    def _spin_once_until_future_complete(
            self, future: Future[Any], timeout_sec: float | TimeoutObject | None = None) -> None:
        self._spin_once(timeout_sec, future.done)

    def shutdown(self, timeout_sec: float | None = None) -> bool:
        done = super().shutdown(timeout_sec)
        if not self._spinning:  # else the spinning thread lets go after its wait
            self._release()
        return done

    def _run_tasks(self) -> bool:
        """Run (or resume) the pending tasks; True if one of them finished."""
        with self._tasks_lock:
            tasks = list(self._tasks)
        finished = False
        for task, _entity, _node in tasks:
            if not task.executing() and not task.done():
                task()
                finished = finished or task.done()
                exc = task.exception() if task.done() else None
                if exc is not None:
                    self._prune_tasks()
                    raise exc
        self._prune_tasks()
        return finished

    def _prune_tasks(self) -> None:
        with self._tasks_lock:
            self._tasks = [t for t in self._tasks if not (t[0].done() or t[0].cancelled())]

    def _spin_once(self, timeout_sec: float | TimeoutObject | None,
                   condition: Callable[[], bool] | None) -> None:
        if isinstance(timeout_sec, TimeoutObject):
            timeout_sec = timeout_sec.timeout
        timeout_ns = timeout_sec_to_nsec(timeout_sec)
        end = time.monotonic_ns() + timeout_ns if timeout_ns > 0 else None
        self._spinning = True
        try:
            while not self._is_shutdown:
                if condition is not None and condition():
                    return
                if self._tasks and self._run_tasks():
                    return
                if self._dirty:
                    self._rebuild()
                left = timeout_ns if end is None else max(0, end - time.monotonic_ns())
                if self._wait_and_run(left):
                    return
                if timeout_ns == 0 or (end is not None and time.monotonic_ns() >= end):
                    return
        finally:
            self._spinning = False
            if self._is_shutdown:
                self._release()

    def _wait_and_run(self, timeout_ns: int) -> bool:
        """One wait, then every ready callback; True if one ran."""
        ws = self._wait_set
        ws.clear_entities()
        for sub in self._subs:
            ws.add_subscription(sub.handle)
        for tmr in self._timers:
            ws.add_timer(tmr.handle)
        for cli in self._clients:
            ws.add_client(cli.handle)
        for srv in self._services:
            ws.add_service(srv.handle)
        for handle in self._guard_handles:
            ws.add_guard_condition(handle)
        for wt in self._waitables:
            wt.add_to_wait_set(ws)
        ws.wait(timeout_ns)
        if self._is_shutdown:
            return False
        if not self._context.ok():
            self._release()
            raise ExternalShutdownException()
        ran = False
        for kind, entities, run in (("subscription", self._subs, self._run_subscription),
                                    ("timer", self._timers, self._run_timer),
                                    ("client", self._clients, self._run_client),
                                    ("service", self._services, self._run_service)):
            ready = ws.get_ready_entities(kind)
            if ready:
                for entity in entities:
                    if entity.handle.pointer in ready:
                        ran = run(entity) or ran
        ready = ws.get_ready_entities("guard_condition")
        if ready:
            for gc in self._node_guards:
                if gc.handle.pointer in ready and gc.callback is not None:
                    self._call(gc.callback)
                    ran = True
            # The executor's own guard: self._dirty is already set by wake(); SIGINT's
            # shuts the context down, seen above after the next wait.
        for wt in self._waitables:
            if wt.is_ready(ws):
                ran = self._run_waitable(wt) or ran
        return ran

    # -- one entity ------------------------------------------------------------------------

    def _call(self, callback: Callable[..., Any], *args: Any) -> None:
        """Call it; a coroutine function runs as a task (resumed by later spins)."""
        if inspect.iscoroutinefunction(callback):
            self._start_task(callback(*args))
        else:
            callback(*args)

    def _start_task(self, coro: Any) -> None:
        task: Task[Any] = Task(_await, (coro,), executor=self)
        with self._tasks_lock:
            self._tasks.append((task, None, None))
        task()
        if task.done() and task.exception() is not None:
            raise task.exception()  # type: ignore[misc]

    def _run_subscription(self, sub: Subscription[Any]) -> bool:
        taken = sub.handle.take_message(sub.msg_type, sub.raw)
        if taken is None:
            return False
        if sub._callback_type is Subscription.CallbackType.MessageOnly:
            self._call(sub.callback, taken[0])
        else:
            self._call(sub.callback, taken[0], taken[1])
        return True

    def _run_timer(self, tmr: Timer) -> bool:
        if not tmr.handle.is_timer_ready():  # rclpy's workaround for cancelled timers
            return False
        try:
            info = tmr.handle.call_timer_with_info()
        except TimerCancelledError:
            return False
        callback = tmr.callback
        if callback is None:
            return True
        cached = self._timer_args.get(id(tmr))
        if cached is None or cached[0] is not callback:
            cached = (callback, _timer_info_arg(callback))
            self._timer_args[id(tmr)] = cached
        if cached[1] is None:
            self._call(callback)
        else:
            timer_info = TimerInfo(expected_call_time=info["expected_call_time"],
                                   actual_call_time=info["actual_call_time"],
                                   clock_type=tmr.clock.clock_type)
            if inspect.iscoroutinefunction(callback):
                self._start_task(callback(**{cached[1]: timer_info}))
            else:
                callback(**{cached[1]: timer_info})
        return True

    def _run_client(self, cli: Any) -> bool:
        header, response = cli.handle.take_response(cli.srv_type.Response)
        if header is None:
            return False
        try:
            future = cli.get_pending_request(header.request_id.sequence_number)
        except KeyError:  # cancelled (e.g. a deadline passed)
            return True
        future._set_executor(self)
        future.set_result(response)  # done callbacks become tasks, as in rclpy
        return True

    def _run_service(self, srv: Any) -> bool:
        request, header = srv.handle.service_take_request(srv.srv_type.Request)
        if header is None:
            return False
        if inspect.iscoroutinefunction(srv.callback):
            async def answer() -> None:
                srv.send_response(await srv.callback(request, srv.srv_type.Response()),
                                  header)
            self._start_task(answer())
        else:
            srv.send_response(srv.callback(request, srv.srv_type.Response()), header)
        return True

    def _run_waitable(self, wt: Any) -> bool:
        data = wt.take_data()
        for future in getattr(wt, "_futures", ()):
            future._set_executor(self)
        self._start_task(wt.execute(data))
        return True


async def _await(coro: Any) -> Any:
    return await coro
