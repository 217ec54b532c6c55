"""worldcloner_ros: WorldCloner (Balloch et al., AAMAS 2023) as a ROS 2 package.

The core (envs, world_model, agent, metrics, experiments) never imports rclpy; the nodes
under ``worldcloner_ros.nodes`` are thin adapters over it.
"""

__version__ = "0.1.0"
