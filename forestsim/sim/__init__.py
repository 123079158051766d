"""The simulated world: forests, the LiDAR ray cast, the compiled physics and revolutions,
the velocity shield, pictures of a flight."""
