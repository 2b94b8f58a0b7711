"""Discovery shim: LeRobot imports every installed ``lerobot_policy_*`` distribution by name.

Importing ``lerobot_ctvam`` registers the ``ctvam`` policy and the ``fetch`` env with LeRobot.
"""

import lerobot_ctvam  # noqa: F401
