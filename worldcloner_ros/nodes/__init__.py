"""The rclpy side of the package: env_node, rule_model_node and policy_node (Node subclasses
with their ``main()``), the main job's and the benchmark's small driver nodes, QoS profiles,
the shared runtime (parameters, diagnostics, clean shutdown) and policy_node's ROS env proxy.
Everything else the nodes do is rclpy-free and lives in :mod:`worldcloner_ros.wire`."""
