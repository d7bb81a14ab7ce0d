"""Bag tools: synthetic driving bags with ground truth (:mod:`.make`) and replay onto ROS topics
(:mod:`.replay`). Reading and writing bags is :mod:`hsm_ros.messages`' (no ROS needed)."""
