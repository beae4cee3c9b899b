"""navlearn: Minato & Asada's environmental-change adaptation for mobile robot navigation.

Importing the package registers the Gymnasium environment ``navlearn/Navigation-v0``.
"""

from gymnasium.envs.registration import register, registry

__version__ = "0.1.0"

ENV_ID = "navlearn/Navigation-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="navlearn.env:NavigationEnv")
