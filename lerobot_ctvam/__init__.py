"""CT-VAM for LeRobot: importing this package registers ``--policy.type=ctvam``, ``--env.type=fetch`` and ``--robot.type=fetch_sim``."""

from lerobot_ctvam.configuration_ctvam import CTVAMConfig
from lerobot_ctvam.processor_ctvam import TaskIdProcessorStep  # registers the step for loading processors
from lerobot_ctvam.envs.config_fetch_sim import FetchSimConfig  # noqa: F401  (registers --robot.type=fetch_sim)
from lerobot_ctvam.envs.configuration_fetch import FetchEnvConfig  # noqa: F401  (registers --env.type=fetch)

__all__ = ["CTVAMConfig", "TaskIdProcessorStep"]
