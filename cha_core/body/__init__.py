"""Body model, SMPL-X parameter layout, kinematics and motion."""
