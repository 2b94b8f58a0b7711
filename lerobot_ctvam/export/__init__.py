"""`ctvam-export`: a CT-VAM checkpoint as a folder that runs without torch or LeRobot (OpenVINO IR graphs,
the processors' statistics, and `ctvam_runner.py`)."""
