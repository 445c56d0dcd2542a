"""The robot's clocks: the physics step and the control rate (DESIGN §2).

Physics steps at 200 Hz (5 ms, the control-visible step; MuJoCo may substep inside it);
the controllers (LBC, IK, retarget, teleop) and the joint state run at 50 Hz, one tick
every 4 physics steps; the cameras at 30 Hz.
"""

from __future__ import annotations

from typing import Final

PHYSICS_HZ: Final = 200
PHYSICS_DT: Final = 0.005  # [s], 1 / PHYSICS_HZ
PHYSICS_STEP_NS: Final = 5_000_000  # [ns], sim time of one physics step
CONTROL_HZ: Final = 50
CONTROL_DT: Final = 0.02  # [s], 1 / CONTROL_HZ
PHYSICS_PER_CONTROL: Final = 4  # physics steps per control tick (200 Hz / 50 Hz)
CAMERA_HZ: Final = 30

assert PHYSICS_DT == 1 / PHYSICS_HZ and PHYSICS_STEP_NS == 1_000_000_000 // PHYSICS_HZ
assert CONTROL_DT == 1 / CONTROL_HZ and PHYSICS_PER_CONTROL * CONTROL_HZ == PHYSICS_HZ
