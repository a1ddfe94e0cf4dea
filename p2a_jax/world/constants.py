"""The map format's fixed numbers, importable without JAX (the command line lists maps with them
before any numeric code loads)."""

#: Half extents of the course robot, an axis-aligned 0.3 x 0.3 x 0.5 m cuboid: (3,) m.
ROBOT_HALF_EXTENTS = (0.15, 0.15, 0.25)
#: Colour of a block written without one: (3,) 0-255.
DEFAULT_COLOR = (128.0, 128.0, 128.0)
#: m, the largest coordinate a map may hold: float32 still resolves 1 cm out there.
MAX_COORDINATE = 1e5
#: m, the clearance p2a plans and checks by default beyond the robot cuboid (MissionConfig.margin,
#: every command's --margin).
PLANNING_MARGIN = 0.15
