"""File formats the engine reads and writes that belong to no single layer above the core (TUM trajectories)."""
