"""Where the work runs besides this process: Ray collectors and Ray sweeps (`navrl.backends.ray`)."""
