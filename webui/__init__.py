"""The viser dashboard (the dashboard issue). Gets callbacks; never steps the sim itself."""
