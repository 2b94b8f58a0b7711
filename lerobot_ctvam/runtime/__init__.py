"""Running a trained policy: the asynchronous chunk queue and the OpenVINO CPU backend."""
