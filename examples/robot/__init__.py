"""The example mobile-robot graph (plain rclpy nodes that know nothing of faultplane)."""
