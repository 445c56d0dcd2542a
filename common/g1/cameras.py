"""The robot's four cameras: their names (MJCF camera names) and the topics they publish on.

Two stereo head cameras on the torso and one camera per wrist; `common.g1.model` mounts them.
"""

from __future__ import annotations

from typing import Final

from common import messages as m

CAMERAS: Final = ("head_left", "head_right", "wrist_left", "wrist_right")
#: camera name -> its image topic (`camera/<name>`).
CAMERA_TOPICS: Final[dict[str, m.Topic]] = dict(zip(CAMERAS, m.CAMERAS, strict=True))

assert all(t.suffix == f"camera/{c}" for c, t in CAMERA_TOPICS.items())
