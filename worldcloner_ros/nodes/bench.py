"""``scripts/bench_ros``: env steps per second through a real env_node process beside the same
env in-process (``experiments/bench_ros.py`` has the timing, the table and the options).

The ROS side is what policy_node sees: a :class:`RosBatchEnv` under a small node in this
process drives env_node (loopback discovery, private domain id).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import rclpy
from rclpy.node import Node

from worldcloner_ros.experiments import bench_ros as bench
from worldcloner_ros.nodes.ros_batch_env import RosBatchEnv
from worldcloner_ros.wire import names
from worldcloner_ros.wire.launcher import NodeProcess, private_domain_id

#: Seconds for env_node to come up and answer.
READY_TIMEOUT_S = 60.0


class BenchNode(Node):
    """The driver's node: a RosBatchEnv on env_node's topics and reset service."""

    def __init__(self, context: rclpy.Context, env_id: str) -> None:
        super().__init__("bench_ros", namespace=names.NAMESPACE, context=context)
        self.env = RosBatchEnv(self, env_id, step_timeout_s=5.0, max_resends=3, ready_timeout_s=READY_TIMEOUT_S,
                               on_reject=lambda error, where: self.get_logger().error(f"{where}: {error}"))

    def close(self) -> None:
        self.env.close()
        self.destroy_node()


def bench_through_ros(env_id: str, num_envs: int, batches: int, seed: int, log_dir: Path) -> dict[str, float]:
    """Start env_node with ``num_envs`` copies and time a RosBatchEnv driving it."""
    domain = private_domain_id(f"bench_ros/{num_envs}")
    env_node = NodeProcess("env_node", {"env_id": env_id, "num_envs": num_envs, "seed": seed, "render_rate_hz": 0.0}, domain, log_dir).start()
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    node = BenchNode(context, env_id)
    try:
        node.env.reset()
        result = bench.timed(node.env.step, num_envs, batches, seed)
        result.update({k: int(v) for k, v in node.env.counts.items()})
        return result
    finally:
        node.close()
        rclpy.try_shutdown(context=context)
        env_node.stop()


def main(argv: list[str] | None = None) -> None:
    args = bench.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench_ros_") as logs:
        result = bench.run_bench(args.env_id, args.copies, args.batches, args.seed,
                                 lambda *spec: bench_through_ros(*spec, log_dir=Path(logs)))
    bench.report(result, args.out)


if __name__ == "__main__":
    main()
