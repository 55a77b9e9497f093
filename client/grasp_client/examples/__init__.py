"""Runnable examples of the grasp client (``python -m grasp_client.examples.robot_loop --help``)."""
