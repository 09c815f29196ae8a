"""The simulated world: the truth, its physics and sensing, collisions, the laser scanner."""
