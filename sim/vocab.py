"""The project's vocabulary, one definition each, imported wherever it is used (the simulator,
the database and its export, the trainer, the server and the dashboard), never mirrored.
A leaf module: it imports nothing, so the storage layer can take it without the simulator."""

VIEWS = ("left", "middle", "right")
"""The three ego cameras, in this order everywhere: rendered, stored (``img_<view>``),
exported, fed to MOBC and shown."""
INTERVENTIONS = ("none", "prompt", "manual")
"""What drove a frame: no one but the policy, a supervisor's prompt (a high-level command the
controller executes), or a supervisor's manual control."""
MOTION_FIELDS = (
    "speed",  # [m/s]
    "accel",  # longitudinal acceleration [m/s^2]
    "s",  # route progress along the desired path [m]
    "lateral",  # signed offset from the desired path, + right [m]
    "x",  # world position [m]
    "y",  # world position [m]
    "heading",  # world heading [rad], highway-env convention (+ toward +y)
    "heading_error",  # heading minus path heading, wrapped to [-pi, pi) [rad]
    "yaw_rate",  # [rad/s]
    "steer",  # executed steer [-1, 1]
    "throttle",  # executed throttle [0, 1]
    "brake",  # executed brake [0, 1]
)
"""The motion state's fields, in the order of ``MotionState.as_vector`` and of the stored
``motion`` column."""
TARGET_DISTANCES = (5.0, 10.0, 20.0, 40.0)
"""Arc lengths ahead of the ego [m] of the route target points (``RoutePlan.targets``)."""
N_TARGETS = len(TARGET_DISTANCES)
"""Route target points per frame, stored as ``2 * N_TARGETS`` numbers."""
BRAKE_ON = 0.05
"""A brake above this (0.4 m/s^2) is a braking action: the label of MOBC's brake decision
(``y_brk`` = 1) and the least brake the policy applies when it decides to brake."""
