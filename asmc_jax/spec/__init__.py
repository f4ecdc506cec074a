"""What sweep and tuning specs share: TOML reading, scalar checks and the robot section."""
