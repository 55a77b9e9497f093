"""Runnable examples of the grasp client (``python -m client.examples.robot_loop --help``)."""
