"""The arm stage: eye poses to bounded camera-pose targets for a UR arm (sim or ur_rtde backend)."""
