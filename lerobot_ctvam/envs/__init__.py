"""Simulated suites for CT-VAM: the Fetch MuJoCo tasks (``--env.type=fetch``) and their scripted experts."""
