"""Third-party import-time notices, dropped: :mod:`sb3_rpmat.common.notices` (re-exported for the env adapters)."""

from sb3_rpmat.common.notices import (
    MUJOCO_ASSET_WARNINGS,
    import_quietly,
    mujoco_warnings_dropped,
    quiet_gym,
    quiet_robotics,
)

__all__ = ["MUJOCO_ASSET_WARNINGS", "import_quietly", "mujoco_warnings_dropped", "quiet_gym", "quiet_robotics"]
