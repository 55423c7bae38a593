"""run_episodes reads the policy's parameters again when an answer does not come.

The summary's `policy` comes from the policy node's get_parameters. An answer can fail to
come (a slow node, or a new client's first answer dropped by the discovery race of
tests/test_ros_service_burst.py); the runner then asks again, up to PARAM_TRIES times, instead
of writing an empty `policy`. Here the runner (in this process, on the default context) asks a
stand-in policy's get_parameters (a probe node spun in a thread) whose first answer comes
1 s after the runner's 2 s wait.
"""

from __future__ import annotations

import threading
import time

import rclpy
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters

from case_agent.ros.run_episodes import PARAM_TRIES, Runner, parse_args
from ros_helpers import Probe

NS = "/params_retry"


def test_a_late_answer_from_the_policy_is_asked_again_not_taken_as_no_parameters():
    asked: list[float] = []

    def answer(request, response):
        asked.append(time.monotonic())
        if len(asked) == 1:
            # later than the runner waits for one answer (2 s), and the second answer, sent
            # after this one, still within its second wait (4 s): 1 s to spare either way
            time.sleep(3.0)
        response.values = [ParameterValue(type=ParameterType.PARAMETER_STRING,
                                          string_value="expert") if name == "mode"
                           else ParameterValue() for name in request.names]
        return response

    policy = Probe("params_retry_policy_host")
    policy.node.create_service(GetParameters, f"{NS}/policy_node/get_parameters", answer)
    spinner = threading.Thread(target=policy.executor.spin, daemon=True)
    spinner.start()
    rclpy.init()
    try:
        node = rclpy.create_node("params_retry_runner")
        runner = Runner(node, parse_args(["--namespaces", NS]))
        assert runner.policy_parameters(NS) == {"mode": "expert"}
        assert len(asked) == 2 <= PARAM_TRIES, asked
        # The client is kept: the parameters read after the run go through the same one.
        assert runner.policy_parameters(NS) == {"mode": "expert"} and len(asked) == 3
        node.destroy_node()
    finally:
        rclpy.shutdown()
        policy.close()
        spinner.join(timeout=5)


def test_forged_parameter_events_are_kept_as_json_the_summary_can_hold():
    """Anyone may publish on /parameter_events: events naming the watched policy with a value
    type rclpy knows no conversion for (rclpy raises RuntimeError), a byte array, a NaN, a
    1 MB string are kept as JSON-safe, bounded values (a string naming the type, hex,
    "nan", the string cut), and the runner goes on taking the next, well-formed one."""
    import json

    from rcl_interfaces.msg import Parameter, ParameterEvent

    from case_agent.ros.run_episodes import POLICY_PARAMS

    forger = Probe("params_forger")
    pub = forger.node.create_publisher(ParameterEvent, "/parameter_events", 10)
    rclpy.init()
    try:
        node = rclpy.create_node("params_forged_runner")
        runner = Runner(node, parse_args(["--namespaces", NS]))
        runner.watching = True
        name = runner.policy_name(NS)
        param = POLICY_PARAMS[0]
        forged = [ParameterValue(type=99),
                  ParameterValue(type=ParameterType.PARAMETER_BYTE_ARRAY,
                                 byte_array_value=[b"\x01", b"\xff"]),
                  ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=float("nan")),
                  ParameterValue(type=ParameterType.PARAMETER_STRING, string_value="x" * 10**6)]
        bad = ParameterEvent(node=name, changed_parameters=[
            Parameter(name=param, value=v) for v in forged])
        good = ParameterEvent(node=name, changed_parameters=[
            Parameter(name=param, value=ParameterValue(type=ParameterType.PARAMETER_STRING,
                                                       string_value="expert"))])
        kept = runner.param_events
        deadline = time.monotonic() + 20
        # Each published until taken (discovery may drop the first ones).
        while (not kept.get(name) or kept[name][-1]["value"] != "expert") \
                and time.monotonic() < deadline:
            pub.publish(good if kept.get(name) else bad)
            forger.spin_for(0.05)
            runner.spin_until(lambda: False, 0.1)
        values = [event["value"] for event in kept.get(name, [])]
        assert values[-1:] == ["expert"] and len(values) >= 5, [str(v)[:80] for v in values]
        assert values[:4] == ["<a parameter value of unknown type 99>", ["01", "ff"], "nan",
                              "x" * 1000 + "... (1000000 characters)"]
        text = json.dumps(kept, allow_nan=False)  # what the summary writes: valid JSON
        assert len(text) < 50 * 4 * 1100
        node.destroy_node()
    finally:
        rclpy.shutdown()
        forger.close()
