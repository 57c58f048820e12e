"""sitl: the simulated world (renderer, flights, mock autopilot, scoring)."""
