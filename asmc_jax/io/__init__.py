"""Files in and out: robot files (MJCF, URDF), MJCF export, gains files, Pinocchio models."""
