"""ROS 2 nodes (rclpy) over the core: env_node, rule_model_node, policy_node, their wire codec
and QoS profiles. Only the modules named ``*_node``, ``qos``, ``diagnostics``, ``params`` and
``ros_batch_env`` import rclpy; the codec and the servers they wrap are plain Python."""
