"""Keep the video encoders' banners out of the terminal (errors still print)."""

import os


def quiet_video_encoders() -> None:
    """SVT-AV1 (LeRobot's dataset videos) prints a page of ``Svt[info]`` lines per episode unless its
    own log level says otherwise; libx264 (rollout videos) logs through FFmpeg, which PyAV controls."""
    os.environ.setdefault("SVT_LOG", "1")  # 1 = errors (SVT-AV1's levels: 0 fatal .. 4 debug)
    import av

    av.logging.set_level(av.logging.ERROR)
