"""Discovery shim.

LeRobot imports every installed distribution named ``lerobot_policy_*`` as a module of that name
(``lerobot.utils.import_utils.register_third_party_plugins``). Importing the real package registers
the ``pocketdp3`` policy config and the ``metaworld_pointcloud`` env config.
"""

import lerobot_pocketdp3  # noqa: F401
