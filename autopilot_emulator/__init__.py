"""A PX4-style multicopter autopilot: controllers, mixer, commander, parameters."""
