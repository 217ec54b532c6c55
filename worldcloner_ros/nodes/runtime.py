"""What every node shares: described parameters, rejection counters on /diagnostics, and
the ``main`` that spins a node and shuts it down cleanly (in the style of ros2/examples)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor
from rclpy._rclpy_pybind11 import RCLError  # rclpy exposes its C errors only here
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.node import Node

from worldcloner_ros.nodes import qos
from worldcloner_ros.wire import names
from worldcloner_ros.wire.codec import RejectKind, WireError

#: Diagnostics publishing period unless a node's ``diagnostics_period_s`` says otherwise.
DEFAULT_DIAGNOSTICS_PERIOD_S = 1.0


@dataclass(frozen=True)
class Param:
    """A node parameter: name, default (its type is the parameter's type) and why it exists."""

    name: str
    default: Any
    description: str


DIAGNOSTICS_PERIOD = Param("diagnostics_period_s", DEFAULT_DIAGNOSTICS_PERIOD_S, "seconds between /diagnostics messages with this node's counters")


def declare_params(node: Node, params: Sequence[Param]) -> dict[str, Any]:
    """Declare ``params`` with descriptions (``ros2 param describe`` shows them); return values."""
    values = {}
    for param in params:
        node.declare_parameter(param.name, param.default, ParameterDescriptor(description=param.description))
        values[param.name] = node.get_parameter(param.name).value
    return values


class Diagnostics:
    """Named counters (messages accepted, rejected by kind, ...) published on /diagnostics.

    A rejection is logged with what was wrong and counted under ``rejected_<kind>`` and
    ``rejected_total``; level is WARN once anything was rejected, or while ``health`` reports
    something (e.g. a blinded stream), so a monitor sees it.
    """

    def __init__(self, node: Node, period_s: float, component: str, counts: Counter[str] | None = None,
                 health: Callable[[], list[str]] | None = None) -> None:
        """``counts``: a counter the wrapped core object already keeps (shared, not copied);
        ``health``: the wrapped object's current warnings."""
        self._node = node
        self._health = health
        self._name = f"{node.get_fully_qualified_name()}: {component}"
        self.counts: Counter[str] = Counter() if counts is None else counts
        self.values: dict[str, str] = {}
        self._publisher = node.create_publisher(DiagnosticArray, names.DIAGNOSTICS, qos.DIAGNOSTICS)
        self._timer = node.create_timer(period_s, self.publish)

    def count(self, key: str, amount: int = 1) -> None:
        self.counts[key] += amount

    def reject(self, error: WireError, where: str) -> None:
        """Log ``error`` (received on ``where``) and count it; the node carries on."""
        self.counts[f"rejected_{error.kind.value}"] += 1
        self.counts["rejected_total"] += 1
        self._node.get_logger().error(f"rejected message on {where}: {error}")

    def publish(self) -> None:
        status = DiagnosticStatus(name=self._name, hardware_id=self._node.get_name())
        rejected = self.counts["rejected_total"]
        warnings = (self._health() if self._health is not None else []) + ([f"{rejected} message(s) rejected"] if rejected else [])
        status.level = DiagnosticStatus.WARN if warnings else DiagnosticStatus.OK
        status.message = "; ".join(warnings) or "ok"
        keys = sorted(set(self.counts) | {f"rejected_{kind.value}" for kind in RejectKind} | {"rejected_total"})
        status.values = [KeyValue(key=k, value=str(self.counts[k])) for k in keys]
        status.values += [KeyValue(key=k, value=v) for k, v in sorted(self.values.items())]
        array = DiagnosticArray(status=[status])
        array.header.stamp = self._node.get_clock().now().to_msg()
        self._publisher.publish(array)


def run_node(factory: Callable[[], Node], args: list[str] | None = None, threads: int = 1) -> None:
    """Spin the node ``factory`` builds until SIGINT/SIGTERM, then shut down cleanly.

    ``threads > 1`` spins a multi-threaded executor, for a node whose service callbacks must stay
    responsive while another callback waits on the wire.
    """
    rclpy.init(args=args)
    node = None
    try:
        node = factory()
        executor = MultiThreadedExecutor(num_threads=threads) if threads > 1 else SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RCLError:
        # SIGINT/SIGTERM shut the context down; an executor thread that was building its wait
        # set at that moment raises RCLError ("context is not valid"): that is the shutdown too
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if close is not None:
                close()
            node.destroy_node()
        rclpy.try_shutdown()

