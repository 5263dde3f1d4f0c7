"""ROS 2 nodes: thin adapters between the core library, CAN and the ROS graph."""
